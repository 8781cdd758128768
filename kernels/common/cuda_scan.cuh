// Block-wide helpers shared by the CUDA kernels (RO compaction, brick marking). CUDA only.
#pragma once
#include <cuda_runtime.h>

namespace pf {

// Exclusive block-wide scan of one int per thread (blockDim.x threads, s: blockDim.x ints of shared memory).
// Returns the exclusive prefix; *total gets the block sum. Contains __syncthreads: call from all threads.
__device__ inline int block_exclusive_scan(int v, int* s, int* total) {
    const int t = threadIdx.x;
    s[t] = v;
    __syncthreads();
    for (int off = 1; off < (int)blockDim.x; off <<= 1) {
        const int add = t >= off ? s[t - off] : 0;
        __syncthreads();
        s[t] += add;
        __syncthreads();
    }
    const int incl = s[t];
    *total = s[blockDim.x - 1];
    __syncthreads();
    return incl - v;
}

}  // namespace pf

// Torch-free CUDA entry point of the registration kernel (kernels/register/register_cuda.cu), called from
// kernels/bindings_cuda.cpp. p.depth is a device pointer; the intrinsics and T are in p (host values).
#pragma once
#include <cuda_runtime_api.h>

#include <cstddef>

#include "register/register_impl.h"

namespace pf {
size_t register_scratch_bytes(int hd, int wd, int hc, int wc);
// out: device [hc, wc] float32 metres (0 = no depth); scratch: register_scratch_bytes(...) device bytes.
cudaError_t register_depth_cuda(const RegisterParams& p, void* scratch, float* out, cudaStream_t stream);
}  // namespace pf

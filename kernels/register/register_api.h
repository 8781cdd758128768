// Torch-free entry point of the registration kernel (called from kernels/bindings.cpp).
#pragma once
#include "register/register_impl.h"

namespace pf {
// out: [hc, wc] float32 metres in the colour camera (0 = no depth).
void register_depth_cpu(const RegisterParams& p, float* out);
}  // namespace pf

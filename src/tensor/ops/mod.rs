//! The fused ops of the tape. Each file keeps an op's forward and its hand-written backward side
//! by side (llm.c style: plain loops plus GEMM calls); every backward is checked against finite
//! differences in `gradcheck` tests. The forward kernels work on plain slices so the tape-free
//! inference path ([`crate::tensor::infer`]) calls the very same code.

pub mod attention;
pub mod elementwise;
pub mod layout;
pub mod linear;
pub mod loss;
pub mod norm;
pub mod recurrent;
pub mod sparse;

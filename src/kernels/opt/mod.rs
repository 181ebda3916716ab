//! Optimised int8 kernels: a second implementation beside the reference
//! kernels of [`super`], bit-identical to them (integer sums are exact, so
//! only their order changes), portable Rust plus an SSE2 micro-kernel on
//! x86_64. No allocation; int16 scratch sized by each `*_scratch_len`; the
//! work depends only on the shapes (no skipping of zeros).

mod activation;
mod attention_s8;
mod conv2d_s8;
mod deformable_s8;
mod gemm_s8;
pub mod isa;
mod linear_s8;
pub(crate) mod norm;
mod pointwise_s8;
mod requant;
mod sincos;

pub(crate) use activation::softmax_cols;
pub use activation::{sigmoid_f32_fast, softmax_rows_f32_fast};
pub use attention_s8::attention_s8_fast;
#[cfg(test)]
pub(crate) use attention_s8::{attention_s8_fast_isa, Args as AttnArgs};
#[cfg(test)]
pub(crate) use conv2d_s8::conv2d_s8_fast_isa;
pub use conv2d_s8::{conv2d_s8_fast, conv2d_s8_fast_rows, conv2d_s8_fast_scratch_len};
pub use deformable_s8::deformable_s8_fast;
pub use gemm_s8::COLS;
pub use linear_s8::{
    block_outputs, linear_s8_acc_blocks, linear_s8_fast, linear_s8_fast_scratch_len,
};
pub(crate) use linear_s8::{linear_s8_acc_by, requant_rows, store_block, StageWords};
pub use pointwise_s8::{pointwise_row_s8_acc, pointwise_row_s8_scratch_len};
pub(crate) use sincos::Sincos;

//! Arena helpers the stages carve their buffers with (a leaf module: the
//! stages, the blocks and the workspace all build on it, it on none of
//! them).

use crate::error::Error;
use crate::kernels::KernelError;

/// Splits `n` elements off the front of `buf` (an error instead of a panic
/// if the arena were too small; the arena constants make that unreachable,
/// and the tests run every stage).
pub(crate) fn carve<T>(buf: &mut [T], n: usize) -> Result<(&mut [T], &mut [T]), Error> {
    buf.split_at_mut_checked(n)
        .ok_or(Error::Kernel(KernelError::ScratchLen))
}

/// Splits `n` points (`[f32; 2]`) off the front of a float buffer.
pub(crate) fn carve_points(
    buf: &mut [f32],
    n: usize,
) -> Result<(&mut [[f32; 2]], &mut [f32]), Error> {
    let (a, rest) = carve(buf, 2 * n)?;
    Ok((a.as_chunks_mut::<2>().0, rest))
}

/// `max` for array lengths in `const` items.
pub(crate) const fn max(a: usize, b: usize) -> usize {
    if a > b {
        a
    } else {
        b
    }
}

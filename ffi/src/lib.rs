//! # diffrefiner-ffi
//!
//! The C libraries of the diffrefiner runtime: `libdiffrefiner_ffi.a`
//! (staticlib) and `libdiffrefiner_ffi.so` (cdylib), declared by
//! `include/diffrefiner.h` (see `docs/FFI.md`). The `dr_*` functions are
//! implemented in `diffrefiner-capi` (`ffi/capi`), an rlib; this crate only
//! re-exports it, so that they, and its bare-metal panic handler, are linked
//! into the libraries and exported from them.
//!
//! Rust callers depend on `diffrefiner-capi`, not on this crate: it has no
//! `rlib` crate type (a cdylib's file names carry no metadata hash, so two
//! builds of it in one target directory would replace each other's rlib).
#![no_std]

pub use diffrefiner_capi::*;

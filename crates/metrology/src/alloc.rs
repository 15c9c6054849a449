//! The allocator of the binaries and the Python module: the system's,
//! asking Linux for transparent huge pages on every large block.
//!
//! Most of a `reconstruct`'s memory is a few blocks of MB (the cloud, its
//! via-frame copy, Model 1's grids and mesh), each touched once. Faulted in
//! 4 KiB at a time they cost a sixth of the run; in 2 MiB pages, where the
//! kernel's THP setting is `madvise` (Debian's default), the whole process
//! runs about a tenth faster (BENCHMARKS, "Reconstruction"). Elsewhere, and
//! off Linux, this is the system allocator unchanged.
//!
//! libtorch allocates through C's `malloc`, not through this allocator:
//! [`keep_freed_memory`] is its part.

use std::alloc::{GlobalAlloc, Layout, System};

/// Blocks from this size on are advised; below it a huge page would mostly
/// hold other allocations.
const LARGE: usize = 4 << 20;

/// The system allocator, with `madvise(MADV_HUGEPAGE)` on blocks of
/// [`LARGE`] bytes or more.
pub struct HugePages;

#[cfg(target_os = "linux")]
fn advise(block: *mut u8, size: usize) {
    const HUGE: usize = 2 << 20;
    let (start, end) = ((block as usize).next_multiple_of(HUGE), (block as usize + size) / HUGE * HUGE);
    if end > start {
        // SAFETY: the range lies within a block just allocated to us; the
        // advice changes how its pages are backed, never their contents.
        unsafe { libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE) };
    }
}

#[cfg(not(target_os = "linux"))]
fn advise(_: *mut u8, _: usize) {}

// SAFETY: every call is the system allocator's; `advise` only adds a hint.
unsafe impl GlobalAlloc for HugePages {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let block = unsafe { System.alloc(layout) };
        if layout.size() >= LARGE && !block.is_null() {
            advise(block, layout.size());
        }
        block
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let block = unsafe { System.alloc_zeroed(layout) };
        if layout.size() >= LARGE && !block.is_null() {
            advise(block, layout.size());
        }
        block
    }

    unsafe fn dealloc(&self, block: *mut u8, layout: Layout) {
        unsafe { System.dealloc(block, layout) }
    }

    unsafe fn realloc(&self, block: *mut u8, layout: Layout, size: usize) -> *mut u8 {
        let moved = unsafe { System.realloc(block, layout, size) };
        if size >= LARGE && !moved.is_null() {
            advise(moved, size);
        }
        moved
    }
}

/// Tells glibc's `malloc` to keep freed memory for the next allocation
/// instead of handing it back to the kernel. libtorch's temporaries of a few
/// MB are otherwise mapped and unmapped op after op, each of their pages a
/// fault when touched again (dear in a VM): a scratch fit ran 2.2 × faster
/// with it, `run`'s own fit 1.16 × (1 min 46 s → 1 min 31 s; the notebook,
/// 2026-12-24, "the policy in pairs"). The
/// process then holds up to about 0.5 GB it has freed. Other C libraries: nothing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets the allocator's thresholds; a value it
    // refuses leaves them as they were.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 128 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

//! Weight buffers of the fast path.
//!
//! A batch-1 denoising step streams every weight from memory once, so large weight matrices
//! (the UNets hold 0.5 to 1 GB) pay for a TLB miss every 4 KiB. Buffers of at least 2 MiB are
//! therefore allocated 2 MiB-aligned and, on Linux, marked for transparent huge pages
//! (`madvise(MADV_HUGEPAGE)`) before they are filled; where the kernel declines, they are
//! ordinary memory.

use std::alloc::Layout;
use std::ptr::NonNull;

const HUGE: usize = 2 << 20;

/// An immutable, possibly huge-page backed copy of a slice.
pub(crate) struct WeightBuf<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
    layout: Option<Layout>,
}

// SAFETY: the buffer is owned, never mutated after construction, and T is plain data.
unsafe impl<T: Copy + Send> Send for WeightBuf<T> {}
unsafe impl<T: Copy + Sync> Sync for WeightBuf<T> {}

impl<T: Copy> WeightBuf<T> {
    /// Copies `v` (`fill(i)` gives element i) into a new buffer of `len` elements.
    pub fn from_fn(len: usize, fill: impl Fn(usize) -> T) -> Self {
        let bytes = len * std::mem::size_of::<T>();
        if len == 0 || std::mem::size_of::<T>() == 0 {
            return Self {
                ptr: NonNull::dangling(),
                len: 0,
                layout: None,
            };
        }
        let align = if bytes >= HUGE {
            HUGE
        } else {
            std::mem::align_of::<T>().max(64)
        };
        let layout = Layout::from_size_align(bytes, align).expect("valid layout");
        // SAFETY: non-zero size checked above.
        let raw = unsafe { std::alloc::alloc(layout) } as *mut T;
        let Some(ptr) = NonNull::new(raw) else {
            std::alloc::handle_alloc_error(layout)
        };
        #[cfg(target_os = "linux")]
        if bytes >= HUGE {
            // SAFETY: the range is this allocation, 2 MiB-aligned; advice only.
            unsafe {
                libc::madvise(
                    raw as *mut libc::c_void,
                    bytes / HUGE * HUGE,
                    libc::MADV_HUGEPAGE,
                );
            }
        }
        for i in 0..len {
            // SAFETY: i < len, inside the allocation.
            unsafe { raw.add(i).write(fill(i)) };
        }
        Self {
            ptr,
            len,
            layout: Some(layout),
        }
    }
}

impl<T: Copy> std::ops::Deref for WeightBuf<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        // SAFETY: ptr holds len initialised elements (or is dangling with len 0).
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }
}

impl<T: Copy> Drop for WeightBuf<T> {
    fn drop(&mut self) {
        if let Some(layout) = self.layout {
            // SAFETY: allocated in from_fn with this layout.
            unsafe { std::alloc::dealloc(self.ptr.as_ptr() as *mut u8, layout) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_what_it_was_given_small_and_large() {
        for len in [0usize, 1, 1000, 3 << 20] {
            let b = WeightBuf::from_fn(len, |i| i as f32 * 0.5);
            assert_eq!(b.len(), len);
            if len > 0 {
                assert_eq!(b[len - 1], (len - 1) as f32 * 0.5);
                assert_eq!(b.as_ptr() as usize % 64, 0);
            }
        }
    }
}

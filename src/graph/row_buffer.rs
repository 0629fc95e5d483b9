//! The banks' growing row buffers, on transparent huge pages where the kernel offers them.
//!
//! A frame reads rows scattered through the whole place bank (the prefilter's survivors:
//! one 4 KB page a row at 1,024 f32 values, 40 MB at 10,000 places), so with 4 KB pages
//! nearly every such row costs a TLB miss and a page walk. The kernel's default on most
//! distributions is to back memory with 2 MB pages only where asked (`madvise`), so the
//! buffer asks, for every allocation it grows into. Where the kernel has no huge pages the
//! advice is refused and the buffer is an ordinary one: the contents never depend on it.

use std::ops::{Deref, DerefMut};

/// A `Vec` of rows that asks for huge pages for each allocation it grows into.
#[derive(Debug, Default)]
pub(crate) struct RowBuffer<T> {
    values: Vec<T>,
}

impl<T: Copy> RowBuffer<T> {
    pub(crate) fn extend_from_slice(&mut self, values: &[T]) {
        let needed = self.values.len() + values.len();
        if needed > self.values.capacity() {
            // Grown by hand so that the advice comes before the copy touches the new pages
            // (pages already touched keep their 4 KB backing).
            let mut grown = Vec::with_capacity(needed.max(2 * self.values.capacity()));
            advise_huge_pages(&grown);
            grown.extend_from_slice(&self.values);
            self.values = grown;
        }
        self.values.extend_from_slice(values);
    }
}

impl<T: Copy> Clone for RowBuffer<T> {
    fn clone(&self) -> Self {
        let mut copy = Self { values: Vec::new() };
        copy.extend_from_slice(&self.values);
        copy
    }
}

impl<T> Deref for RowBuffer<T> {
    type Target = [T];

    fn deref(&self) -> &[T] {
        &self.values
    }
}

impl<T> DerefMut for RowBuffer<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.values
    }
}

/// Only whole, aligned 2 MB pages inside the allocation can be huge; smaller buffers are
/// left alone (the advice would cover nothing).
const HUGE_PAGE: usize = 2 << 20;

/// Advises huge pages for the aligned 2 MB blocks inside `values`' allocation (its spare
/// capacity included, where the next rows will be written).
fn advise_huge_pages<T>(values: &Vec<T>) {
    #[cfg(target_os = "linux")]
    {
        let start = values.as_ptr() as usize;
        let end = start + values.capacity() * std::mem::size_of::<T>();
        let (lo, hi) = (start.next_multiple_of(HUGE_PAGE), end / HUGE_PAGE * HUGE_PAGE);
        if hi > lo {
            // SAFETY: [lo, hi) lies inside the vector's own allocation, and MADV_HUGEPAGE
            // changes how the pages are backed, never their contents. Failure (a kernel
            // without transparent huge pages) leaves the memory as it was, so it is ignored.
            unsafe { libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE) };
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = values;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn holds_what_was_appended_across_reallocations() {
        let mut buffer = RowBuffer::<f32>::default();
        let mut plain = Vec::new();
        for i in 0..5000 {
            let row: Vec<f32> = (0..97).map(|k| (i * 97 + k) as f32).collect();
            buffer.extend_from_slice(&row);
            plain.extend_from_slice(&row);
        }
        assert_eq!(&buffer[..], &plain[..]);
        buffer[3] = -1.0;
        let copy = buffer.clone();
        assert_eq!(copy[3], -1.0);
        assert_eq!(copy.len(), plain.len());
    }

    /// The advice reaches the kernel: the mapping holding a large buffer is flagged for
    /// huge pages (`hg` in smaps' VmFlags), on Linux kernels that have them.
    #[cfg(target_os = "linux")]
    #[test]
    fn large_buffers_are_flagged_for_huge_pages() {
        let thp = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled");
        if thp.map_or(true, |mode| mode.contains("[never]")) {
            eprintln!("skipped: this kernel offers no transparent huge pages");
            return;
        }
        let mut buffer = RowBuffer::<f32>::default();
        for _ in 0..2048 {
            buffer.extend_from_slice(&[1.0; 4096]);
        }
        let middle = buffer.as_ptr() as usize + buffer.len() * std::mem::size_of::<f32>() / 2;
        let smaps = std::fs::read_to_string("/proc/self/smaps").expect("smaps is readable");
        let mut in_mapping = false;
        let mut flags = None;
        for line in smaps.lines() {
            if let Some((range, _)) = line.split_once(' ') {
                if let Some((lo, hi)) = range.split_once('-') {
                    if let (Ok(lo), Ok(hi)) = (usize::from_str_radix(lo, 16), usize::from_str_radix(hi, 16)) {
                        in_mapping = (lo..hi).contains(&middle);
                        continue;
                    }
                }
            }
            if in_mapping {
                if let Some(f) = line.strip_prefix("VmFlags:") {
                    flags = Some(f.split_whitespace().map(str::to_string).collect::<Vec<_>>());
                }
            }
        }
        let flags = flags.expect("the buffer's mapping is in smaps");
        assert!(flags.iter().any(|f| f == "hg"), "VmFlags {flags:?}");
    }
}

//! 32-bit words in an anonymous memory mapping of their own: the bulk of an export's copy
//! of a graph (its edges, its unit vectors). Dropped, a mapping goes back to the kernel at
//! once. A heap block of the same size would stay resident after the export: the server
//! tunes glibc to keep freed blocks for the model's next batch
//! (`model::kernels::alloc::keep_large_blocks`), and even `malloc_trim` leaves the top of a
//! thread's arena alone, so a 14 MB copy stayed in RSS in every arena that had made one.

use std::ops::Range;

use memmap2::MmapMut;

enum Bytes {
    Mapped(MmapMut),
    /// Where no mapping could be made: the heap, kept or not as the allocator decides.
    Heap(Vec<u8>),
}

pub(super) struct Words {
    bytes: Bytes,
}

/// Writes words one after another into a [`Words`] being built.
pub(super) struct WordWriter<'a> {
    out: &'a mut [u8],
    at: usize,
}

impl WordWriter<'_> {
    /// Panics past the length the [`Words`] was built with.
    #[inline]
    pub(super) fn push(&mut self, word: u32) {
        self.out[self.at..self.at + WORD].copy_from_slice(&word.to_le_bytes());
        self.at += WORD;
    }
}

const WORD: usize = 4;

impl Words {
    /// `len` words, written by `fill` (zeros where it writes none).
    pub(super) fn build(len: usize, fill: impl FnOnce(&mut WordWriter)) -> Words {
        let mut bytes = match MmapMut::map_anon(len * WORD) {
            Ok(map) => Bytes::Mapped(map),
            Err(e) => {
                tracing::warn!(error = %e, bytes = len * WORD, "no anonymous mapping for an export; using the heap");
                Bytes::Heap(vec![0; len * WORD])
            }
        };
        let out = match &mut bytes {
            Bytes::Mapped(map) => &mut map[..],
            Bytes::Heap(vec) => &mut vec[..],
        };
        fill(&mut WordWriter { out, at: 0 });
        Words { bytes }
    }

    /// The first `len` words of `words`.
    pub(super) fn collect(len: usize, words: impl IntoIterator<Item = u32>) -> Words {
        Words::build(len, |w| words.into_iter().take(len).for_each(|word| w.push(word)))
    }

    fn bytes(&self) -> &[u8] {
        match &self.bytes {
            Bytes::Mapped(map) => map,
            Bytes::Heap(vec) => vec,
        }
    }

    pub(super) fn len(&self) -> usize {
        self.bytes().len() / WORD
    }

    pub(super) fn get(&self, i: usize) -> u32 {
        let b = &self.bytes()[i * WORD..(i + 1) * WORD];
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }

    /// Words `range` as f32 bits, into `out` (cleared first).
    pub(super) fn f32s_into(&self, range: Range<usize>, out: &mut Vec<f32>) {
        out.clear();
        let bytes = &self.bytes()[range.start * WORD..range.end * WORD];
        out.extend(bytes.chunks_exact(WORD).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
    }

    /// Whether the words live in a mapping of their own (not the heap).
    #[cfg(test)]
    pub(super) fn is_mapped(&self) -> bool {
        matches!(self.bytes, Bytes::Mapped(_))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_round_trip_in_a_mapping() {
        let values: Vec<u32> = (0..10_000u32).map(|i| i.wrapping_mul(2_654_435_761)).collect();
        let words = Words::collect(values.len(), values.iter().copied());
        assert!(words.is_mapped());
        assert_eq!(words.len(), values.len());
        assert!((0..values.len()).all(|i| words.get(i) == values[i]));
        let floats = [1.5f32, -0.0, f32::MIN_POSITIVE, 0.999_999_94];
        let words = Words::collect(floats.len(), floats.iter().map(|f| f.to_bits()));
        let mut out = vec![7.0];
        words.f32s_into(1..4, &mut out);
        assert_eq!(
            out.iter().map(|f| f.to_bits()).collect::<Vec<_>>(),
            floats[1..].iter().map(|f| f.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(Words::collect(0, []).len(), 0);
    }
}

//! The published `results.json`, written row by row: the same bytes as
//! `serde_json::to_vec(&results_json(..))`, without its N x N matrices in memory (one row
//! of N numbers at a time).

use std::io::{self, Write};

use crate::graph::mapper::unit_dot;
use crate::graph::scene_graph::snapshot::ResultsExport;

impl ResultsExport {
    /// Writes the document. O(N² · D), twice with `pp-sim`: the matrix is recomputed, not
    /// kept.
    pub fn write<W: Write>(&self, w: &mut W) -> io::Result<()> {
        w.write_all(b"{\"video_id\":")?;
        serde_json::to_writer(&mut *w, &self.video_id)?;
        w.write_all(b",\"p-p\":")?;
        let threshold = self.pp_threshold;
        self.write_matrix(w, |s| if s > threshold { 1.0 } else { 0.0 })?;
        w.write_all(b",\"detections\":{")?;
        for (k, (frame_id, detections)) in self.rows.iter().enumerate() {
            if k > 0 {
                w.write_all(b",")?;
            }
            serde_json::to_writer(&mut *w, frame_id)?;
            w.write_all(b":")?;
            serde_json::to_writer(&mut *w, detections)?;
        }
        w.write_all(b"}")?;
        if self.with_pp_sim {
            w.write_all(b",\"pp-sim\":")?;
            self.write_matrix(w, f64::from)?;
        }
        w.write_all(b"}")
    }

    /// The N x N matrix of `value(similarity)`, as nested JSON arrays of floats.
    fn write_matrix<W: Write>(&self, w: &mut W, value: impl Fn(f32) -> f64) -> io::Result<()> {
        let n = self.rows.len();
        let mut row = Vec::with_capacity(n);
        let (mut unit_a, mut unit_b) = (Vec::with_capacity(self.dim), Vec::with_capacity(self.dim));
        w.write_all(b"[")?;
        for a in 0..n {
            row.clear();
            self.unit_row(a, &mut unit_a);
            for b in 0..n {
                self.unit_row(b, &mut unit_b);
                row.push(value(unit_dot(&unit_a, &unit_b)));
            }
            if a > 0 {
                w.write_all(b",")?;
            }
            serde_json::to_writer(&mut *w, &row)?;
        }
        w.write_all(b"]")
    }
}

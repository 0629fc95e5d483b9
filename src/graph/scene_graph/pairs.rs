//! hloc / COLMAP image pairs, written line by line.

use std::borrow::Cow;
use std::collections::HashMap;
use std::io::{self, Write};

use crate::graph::frame_id::pairs_token;
use crate::graph::scene_graph::snapshot::GraphExport;

impl GraphExport {
    /// `"name_a name_b"` per place-place edge, each pair once with the earlier place first.
    /// Names come from `image_names` (frame id -> file name), falling back to the frame id.
    pub fn write_pairs<W: Write>(&self, image_names: &HashMap<String, String>, w: &mut W) -> io::Result<()> {
        // One token per name, so one edge is one `a b` line whatever was stored.
        let names: Vec<Cow<str>> = self
            .places
            .iter()
            .map(|p| pairs_token(image_names.get(&p.frame_id).map_or(p.frame_id.as_str(), String::as_str)))
            .collect();
        for (i, name) in names.iter().enumerate() {
            for (other, _) in self.edges_from(i) {
                writeln!(w, "{name} {}", names[other])?;
            }
        }
        Ok(())
    }
}

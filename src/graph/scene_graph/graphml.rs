//! GraphML with typed nodes and edges, written line by line; every string is XML-escaped.

use std::io::{self, Write};

use crate::graph::scene_graph::snapshot::GraphExport;
use crate::graph::scene_graph::{detection_record, UNKNOWN_LABEL};

/// `s` as XML 1.0 character data or attribute text. XML 1.0 cannot carry C0 controls
/// other than tab/newline/CR, U+FFFE or U+FFFF at all, even as character references, so
/// they become U+FFFD; tab, newline and CR are written as references so a parser does not
/// normalise them away (attribute values turn them into spaces, CR+LF into LF).
pub(super) fn xml_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\t' => out.push_str("&#9;"),
            '\n' => out.push_str("&#10;"),
            '\r' => out.push_str("&#13;"),
            c if (c as u32) < 0x20 || c == '\u{FFFE}' || c == '\u{FFFF}' => out.push('\u{FFFD}'),
            c => out.push(c),
        }
    }
    out
}

const KEYS: [(&str, &str, &str, &str); 9] = [
    ("d_type", "node", "type", "string"),
    ("d_frame", "node", "frame_id", "string"),
    ("d_label", "node", "label", "long"),
    ("d_uniq", "node", "uniq", "string"),
    ("d_etype", "edge", "type", "string"),
    ("d_sim", "edge", "similarity", "double"),
    ("d_bbox", "edge", "bbox", "string"),
    ("d_elabel", "edge", "label", "long"),
    ("d_score", "edge", "score", "double"),
];

impl GraphExport {
    /// GraphML: places, objects, place-place edges, then place-object edges.
    pub fn write_graphml<W: Write>(&self, w: &mut W) -> io::Result<()> {
        w.write_all(b"<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n")?;
        w.write_all(b"<graphml xmlns=\"http://graphml.graphdrawing.org/xmlns\">\n")?;
        for (id, domain, name, ty) in KEYS {
            writeln!(w, "  <key id=\"{id}\" for=\"{domain}\" attr.name=\"{name}\" attr.type=\"{ty}\"/>")?;
        }
        w.write_all(b"  <graph id=\"G\" edgedefault=\"undirected\">\n")?;
        for (i, place) in self.places.iter().enumerate() {
            writeln!(
                w,
                "    <node id=\"place:{i}\"><data key=\"d_type\">place</data><data key=\"d_frame\">{}</data></node>",
                xml_escape(&place.frame_id)
            )?;
        }
        for obj in &self.objects {
            let first = detection_record(&obj.appearances[0]);
            writeln!(
                w,
                "    <node id=\"object:{}\"><data key=\"d_type\">object</data><data key=\"d_label\">{}</data><data key=\"d_uniq\">{}</data></node>",
                obj.id,
                obj.label.unwrap_or(UNKNOWN_LABEL),
                xml_escape(&first.uniq)
            )?;
        }
        for i in 0..self.places.len() {
            for (other, similarity) in self.edges_from(i) {
                writeln!(
                    w,
                    "    <edge source=\"place:{i}\" target=\"place:{other}\"><data key=\"d_etype\">place-place</data><data key=\"d_sim\">{similarity}</data></edge>",
                )?;
            }
        }
        for obj in &self.objects {
            for a in &obj.appearances {
                let d = detection_record(a);
                let b = d.bbox;
                writeln!(
                    w,
                    "    <edge source=\"place:{}\" target=\"object:{}\"><data key=\"d_etype\">place-object</data><data key=\"d_bbox\">{} {} {} {}</data><data key=\"d_elabel\">{}</data><data key=\"d_score\">{}</data></edge>",
                    a.place, obj.id, b[0], b[1], b[2], b[3], d.label, d.score
                )?;
            }
        }
        w.write_all(b"  </graph>\n</graphml>\n")
    }
}

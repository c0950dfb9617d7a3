//! Markdown (GitHub-flavoured) tables: a header, a column alignment, rows of cells.
//!
//! ```
//! use gcl::report::table::{Align, Table};
//! let mut t = Table::new(["method", "distance"]);
//! t.align(1, Align::Right).row(["GCL", "0.12"]).row(["RelEnt", "0.31"]);
//! assert_eq!(t.to_markdown(), "| method | distance |\n|---|---:|\n| GCL | 0.12 |\n| RelEnt | 0.31 |\n");
//! ```

use std::fmt;

/// How a column's cells are aligned when rendered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Align {
    /// The renderer's default (`---`), left in practice.
    #[default]
    Default,
    /// `:---`
    Left,
    /// `:---:`
    Center,
    /// `---:`, for numbers.
    Right,
}

impl Align {
    fn marker(self) -> &'static str {
        match self {
            Align::Default => "---",
            Align::Left => ":---",
            Align::Center => ":---:",
            Align::Right => "---:",
        }
    }
}

/// A table under construction; [`Table::to_markdown`] (or `Display`) renders it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    header: Vec<String>,
    align: Vec<Align>,
    rows: Vec<Vec<String>>,
}

impl Table {
    /// A table with these column headers and no rows.
    pub fn new<S: Into<String>>(header: impl IntoIterator<Item = S>) -> Table {
        let header: Vec<String> = header.into_iter().map(Into::into).collect();
        Table { align: vec![Align::Default; header.len()], header, rows: Vec::new() }
    }

    /// Aligns column `column` (from 0); a column that does not exist is ignored.
    pub fn align(&mut self, column: usize, align: Align) -> &mut Self {
        if let Some(a) = self.align.get_mut(column) {
            *a = align;
        }
        self
    }

    /// Appends a row. A row shorter than the header is padded with empty cells; a longer one
    /// keeps its extra cells (renderers ignore them, but nothing is lost from the source).
    pub fn row<S: Into<String>>(&mut self, cells: impl IntoIterator<Item = S>) -> &mut Self {
        self.rows.push(cells.into_iter().map(Into::into).collect());
        self
    }

    /// The number of rows, the header not counted.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// The table as Markdown: `| a | b |` lines, the alignment line after the header, each line
    /// ending in a newline. Cell text is made safe for a table: `|` is escaped and line breaks
    /// become spaces, since either would otherwise split or end the row.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let line = |s: &mut String, cells: &mut dyn Iterator<Item = &str>| {
            s.push('|');
            for c in cells {
                s.push(' ');
                s.push_str(&escape(c));
                s.push_str(" |");
            }
            s.push('\n');
        };
        line(&mut s, &mut self.header.iter().map(String::as_str));
        s.push('|');
        for a in &self.align {
            s.push_str(a.marker());
            s.push('|');
        }
        s.push('\n');
        for row in &self.rows {
            let padding = self.header.len().saturating_sub(row.len());
            line(&mut s, &mut row.iter().map(String::as_str).chain(std::iter::repeat_n("", padding)));
        }
        s
    }
}

impl fmt::Display for Table {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.to_markdown())
    }
}

fn escape(cell: &str) -> std::borrow::Cow<'_, str> {
    if cell.contains(['|', '\n', '\r']) {
        cell.replace('|', "\\|").replace("\r\n", " ").replace(['\n', '\r'], " ").into()
    } else {
        cell.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_header_alignment_and_rows() {
        let mut t = Table::new(["a", "b", "c", "d"]);
        t.align(1, Align::Left).align(2, Align::Center).align(3, Align::Right).align(9, Align::Right);
        t.row(["1", "2", "3", "4"]);
        assert_eq!(t.to_markdown(), "| a | b | c | d |\n|---|:---|:---:|---:|\n| 1 | 2 | 3 | 4 |\n");
        assert_eq!(t.to_string(), t.to_markdown());
        assert_eq!((t.len(), t.is_empty()), (1, false));
    }

    #[test]
    fn short_rows_are_padded_long_ones_kept_and_cells_escaped() {
        let mut t = Table::new(vec!["x".to_string(), "y".to_string()]);
        t.row(["only"]).row(["a", "b", "extra"]).row(["p|q", "two\nlines"]).row(Vec::<String>::new());
        assert_eq!(
            t.to_markdown(),
            "| x | y |\n|---|---|\n| only |  |\n| a | b | extra |\n| p\\|q | two lines |\n|  |  |\n"
        );
    }

    #[test]
    fn an_empty_table_is_its_header() {
        let t = Table::new(["only"]);
        assert!(t.is_empty());
        assert_eq!(t.to_markdown(), "| only |\n|---|\n");
        assert_eq!(Table::new(Vec::<&str>::new()).to_markdown(), "|\n|\n");
    }
}

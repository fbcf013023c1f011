//! A minimal reader for the comma-separated tables the tools consume
//! (PointNetVLAD `pointcloud_locations_20m.csv`, the demo's `poses.csv`):
//! a header row of column names (matched case-insensitively, trimmed), then
//! rows of fields. Blank lines are skipped. Errors name the file and the
//! 1-based line of the row.

use anyhow::{anyhow, Context, Result};
use std::path::{Path, PathBuf};

/// A parsed table: lower-cased header names and the rows' fields.
#[derive(Clone, Debug)]
pub struct Table {
    path: PathBuf,
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

/// One row of a [`Table`], with typed access that reports where it failed.
#[derive(Clone, Copy, Debug)]
pub struct Row<'a> {
    table: &'a Table,
    /// 0-based row index (line `index + 2` of the file).
    index: usize,
}

impl Table {
    /// Reads and splits `path`; fails on an unreadable or empty file.
    pub fn read(path: &Path) -> Result<Table> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Table::parse(path, &text)
    }

    /// Splits `text` (named `path` in errors).
    pub fn parse(path: &Path, text: &str) -> Result<Table> {
        let split = |l: &str| l.split(',').map(|s| s.trim().to_string()).collect();
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let header: Vec<String> = split(
            lines
                .next()
                .ok_or_else(|| anyhow!("{}: empty csv", path.display()))?,
        );
        let header = header.iter().map(|h| h.to_ascii_lowercase()).collect();
        Ok(Table {
            path: path.to_path_buf(),
            header,
            rows: lines.map(split).collect(),
        })
    }

    /// The index of column `name`, an error naming the file if absent.
    pub fn col(&self, name: &str) -> Result<usize> {
        self.opt_col(name)
            .ok_or_else(|| anyhow!("{}: no column '{name}' in the header", self.path.display()))
    }

    /// The index of column `name`, if present.
    pub fn opt_col(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| h == name)
    }

    /// The rows, in file order.
    pub fn rows(&self) -> impl Iterator<Item = Row<'_>> {
        (0..self.rows.len()).map(move |index| Row { table: self, index })
    }
}

impl<'a> Row<'a> {
    /// Field `c` as text; an error if the row is short.
    pub fn str(&self, c: usize) -> Result<&'a str> {
        self.table.rows[self.index]
            .get(c)
            .map(String::as_str)
            .ok_or_else(|| {
                anyhow!(
                    "{}: row {} is short",
                    self.table.path.display(),
                    self.index + 2
                )
            })
    }

    /// Field `c` as a number; an error naming the row and the text if not.
    pub fn num(&self, c: usize) -> Result<f64> {
        let s = self.str(c)?;
        s.parse::<f64>().with_context(|| {
            format!(
                "{}: row {}: bad number '{s}'",
                self.table.path.display(),
                self.index + 2
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_rows_and_errors() {
        let p = Path::new("t.csv");
        let t = Table::parse(p, "Timestamp, Northing ,easting\n\n1,2.5,3\n4,x,6\n7\n").unwrap();
        assert_eq!(t.col("northing").unwrap(), 1);
        assert!(t.opt_col("heading").is_none());
        let e = t.col("heading").unwrap_err().to_string();
        assert!(e.contains("t.csv") && e.contains("heading"), "{e}");
        let rows: Vec<_> = t.rows().collect();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].str(0).unwrap(), "1");
        assert_eq!(rows[0].num(1).unwrap(), 2.5);
        let e = rows[1].num(1).unwrap_err().to_string();
        assert!(e.contains("row 3") && e.contains("'x'"), "{e}");
        let e = rows[2].num(2).unwrap_err().to_string();
        assert!(e.contains("row 4 is short"), "{e}");
        assert!(Table::parse(p, "\n\n").is_err());
    }
}

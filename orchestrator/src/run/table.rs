//! The run dir's tables (metrics.csv, eval_curve.csv, results' per-seed CSVs): a header row and
//! rows, read and written through the `csv` crate so every reader agrees on quoting and columns.

use std::path::{Path, PathBuf};

use anyhow::{Context, anyhow};

/// A CSV file with a header row, held in memory.
#[derive(Debug, Clone)]
pub struct Table {
    /// Where it was read from, for messages.
    pub path: PathBuf,
    pub header: Vec<String>,
    pub rows: Vec<csv::StringRecord>,
}

impl Table {
    pub fn read(path: &Path) -> anyhow::Result<Table> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Table::parse(path, &text)
    }

    /// `text` as a table; `path` names it in messages. Blank lines are skipped; a row with another
    /// number of fields than the header is an error.
    pub fn parse(path: &Path, text: &str) -> anyhow::Result<Table> {
        let mut reader = csv::ReaderBuilder::new().from_reader(text.as_bytes());
        let header = reader
            .headers()
            .with_context(|| format!("reading {}'s header", path.display()))?
            .iter()
            .map(String::from)
            .collect();
        let rows = reader
            .records()
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("reading {}", path.display()))?;
        Ok(Table {
            path: path.to_path_buf(),
            header,
            rows,
        })
    }

    /// The index of column `name`, or an error naming the columns there are.
    pub fn column(&self, name: &str) -> anyhow::Result<usize> {
        self.header.iter().position(|h| h == name).ok_or_else(|| {
            anyhow!(
                "{} has no column {name}; columns: {}",
                self.path.display(),
                self.header.join(", ")
            )
        })
    }

    /// Column `name` as numbers (`nan` where there is no figure); an unreadable field is an error
    /// naming its line.
    pub fn numbers(&self, name: &str) -> anyhow::Result<Vec<f64>> {
        let at = self.column(name)?;
        self.rows
            .iter()
            .map(|row| {
                let field = row.get(at).unwrap_or_default();
                field.trim().parse::<f64>().with_context(|| {
                    format!(
                        "{} line {}: {name} is {field:?}, not a number",
                        self.path.display(),
                        row.position().map_or(0, |p| p.line())
                    )
                })
            })
            .collect()
    }

    /// The (x, y) pairs of two columns, rows whose y is not finite left out.
    pub fn points(&self, x: &str, y: &str) -> anyhow::Result<Vec<(f64, f64)>> {
        let pairs = self.numbers(x)?.into_iter().zip(self.numbers(y)?);
        Ok(pairs.filter(|(_, y)| y.is_finite()).collect())
    }

    /// The rows (header first) without the columns `drop` picks.
    pub fn without(&self, drop: impl Fn(&str) -> bool) -> Vec<Vec<String>> {
        let keep: Vec<usize> = (0..self.header.len())
            .filter(|&i| !drop(&self.header[i]))
            .collect();
        let pick = |fields: Vec<&str>| keep.iter().map(|&i| fields[i].to_string()).collect();
        std::iter::once(pick(self.header.iter().map(String::as_str).collect()))
            .chain(self.rows.iter().map(|r| {
                pick(
                    (0..self.header.len())
                        .map(|i| r.get(i).unwrap_or(""))
                        .collect(),
                )
            }))
            .collect()
    }

    /// Every row deserialized by column name into `T` (columns `T` does not name are ignored); an
    /// unreadable row is an error naming its line.
    pub fn records<T: serde::de::DeserializeOwned>(&self) -> anyhow::Result<Vec<T>> {
        let header = csv::StringRecord::from(self.header.clone());
        self.rows
            .iter()
            .map(|row| self.record(&header, row))
            .collect()
    }

    /// The last row deserialized by column name into `T`, as [`Table::records`] reads each.
    pub fn last<T: serde::de::DeserializeOwned>(&self) -> anyhow::Result<Option<T>> {
        let header = csv::StringRecord::from(self.header.clone());
        let last = self.rows.last();
        last.map(|row| self.record(&header, row)).transpose()
    }

    fn record<T: serde::de::DeserializeOwned>(
        &self,
        header: &csv::StringRecord,
        row: &csv::StringRecord,
    ) -> anyhow::Result<T> {
        row.deserialize(Some(header)).with_context(|| {
            format!(
                "{} line {}: unreadable row",
                self.path.display(),
                row.position().map_or(0, |p| p.line())
            )
        })
    }
}

/// One CSV line of `fields` (no newline), quoted where a field needs it.
pub fn line<I, S>(fields: I) -> String
where
    I: IntoIterator<Item = S>,
    S: AsRef<[u8]>,
{
    let mut writer = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    // Writing to memory cannot fail; a field that could not be written would be lost, so the
    // error is kept as text in its place rather than dropped.
    if let Err(e) = writer.write_record(fields) {
        return format!("unwritable row: {e}");
    }
    let bytes = writer.into_inner().unwrap_or_default();
    String::from_utf8_lossy(&bytes)
        .trim_end_matches('\n')
        .to_string()
}

/// The text of a table: `header`, then `rows`, each line quoted where needed.
pub fn text<R, I, S>(header: &[&str], rows: R) -> String
where
    R: IntoIterator<Item = I>,
    I: IntoIterator<Item = S>,
    S: AsRef<[u8]>,
{
    let mut out = line(header) + "\n";
    for row in rows {
        out.push_str(&line(row));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_with_commas_and_quotes_round_trip_and_columns_go_by_name() {
        let path = Path::new("t.csv");
        let text = text(
            &["a", "note", "b"],
            [["1", "x, \"y\"\nz", "nan"], ["2", "plain", "3.5"]],
        );
        let t = Table::parse(path, &text).expect("parses");
        assert_eq!(t.rows.len(), 2);
        assert_eq!(&t.rows[0][1], "x, \"y\"\nz");
        assert_eq!(t.points("a", "b").expect("numbers"), vec![(2.0, 3.5)]);
        assert!(t.numbers("note").is_err());
        let e = t.column("c").expect_err("no such column").to_string();
        assert!(e.contains("columns: a, note, b"), "{e}");
        #[derive(serde::Deserialize)]
        struct Last {
            b: f64,
            a: u64,
        }
        let last: Last = t.last().expect("row").expect("a last row");
        assert_eq!((last.a, last.b), (2, 3.5));
        assert_eq!(t.without(|c| c == "note")[2], ["2", "3.5"]);
    }

    #[test]
    fn a_plain_row_is_written_as_the_fields_joined_by_commas() {
        assert_eq!(
            line(["1", "2.500", "nan", "host=2;b=1"]),
            "1,2.500,nan,host=2;b=1"
        );
    }

    #[test]
    fn a_row_of_another_width_is_an_error() {
        let t = Table::parse(Path::new("m.csv"), "a,b\n1,2\n\n3,4\n").expect("blank line skipped");
        assert_eq!(t.numbers("b").expect("numbers"), [2.0, 4.0]);
        let e = Table::parse(Path::new("m.csv"), "a,b\n1,2\n3\n").expect_err("short row");
        assert!(format!("{e:#}").contains("m.csv"), "{e:#}");
    }
}

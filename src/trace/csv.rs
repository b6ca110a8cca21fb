//! A small, fast CSV scanner for the trace format (`docs/TRACE_FORMAT.md`): header row, comma
//! separated, no quoting. The whole file is read into memory, lines are found with the standard
//! library's `memchr`-based byte search, and each value is parsed only when a reader asks for it.
//! Every error names the file, the line and the column (1-based index and header name).
//!
//! Numbers of the common plain form `[-]digits[.digits]` with at most 15 digits are converted by
//! Clinger's fast path (an integer below 2⁵³ divided by an exact power of ten: one correctly
//! rounded IEEE division, so the result is bit-identical to `str::parse`); everything else goes
//! to `str::parse::<f64>`.
//!
//! Accepted: CRLF or LF line ends, a missing final newline, blank lines, a UTF-8 byte-order mark,
//! spaces around values. Not accepted: quoted fields (ids are free text without commas).

use std::path::Path;

use super::TraceError;

/// One CSV file of a trace, held in memory.
pub(crate) struct CsvFile {
    /// The path as shown in errors.
    pub file: String,
    text: String,
}

impl CsvFile {
    /// Read `dir/name`. `Ok(None)` when the file does not exist and is not `required`.
    pub(super) fn open(dir: &Path, name: &str, required: bool) -> Result<Option<CsvFile>, TraceError> {
        let path = dir.join(name);
        let file = path.display().to_string();
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return if required {
                    Err(TraceError::File { file, problem: "required file is missing".into() })
                } else {
                    Ok(None)
                };
            }
            Err(source) => return Err(TraceError::Io { file, source }),
        };
        let text = match String::from_utf8(bytes) {
            Ok(t) => t,
            Err(e) => {
                let at = e.utf8_error().valid_up_to();
                let line = 1 + e.as_bytes()[..at].iter().filter(|&&b| b == b'\n').count() as u64;
                return Err(TraceError::Line { file, line, problem: "text is not valid UTF-8".into() });
            }
        };
        Ok(Some(CsvFile { file, text }))
    }

    /// The header and the body. An empty file (no header) is an error.
    pub(super) fn table(&self) -> Result<Table<'_>, TraceError> {
        let text = self.text.strip_prefix('\u{feff}').unwrap_or(&self.text);
        let mut line = 0u64;
        let mut rest = text;
        while !rest.is_empty() {
            line += 1;
            let (head, tail) = match rest.find('\n') {
                Some(i) => (&rest[..i], &rest[i + 1..]),
                None => (rest, ""),
            };
            rest = tail;
            let head = head.strip_suffix('\r').unwrap_or(head);
            if head.trim_ascii().is_empty() {
                continue;
            }
            let header: Vec<&str> = head.split(',').map(str::trim_ascii).collect();
            return Ok(Table { file: &self.file, header, body: rest, first_line: line + 1 });
        }
        Err(TraceError::File { file: self.file.clone(), problem: "empty file: no header row".into() })
    }
}

/// The parsed header of a CSV file and its unparsed body.
pub(crate) struct Table<'a> {
    pub file: &'a str,
    header: Vec<&'a str>,
    body: &'a str,
    first_line: u64,
}

impl<'a> Table<'a> {
    /// Index of an optional column.
    pub(super) fn col(&self, name: &str) -> Option<usize> {
        self.header.iter().position(|h| *h == name)
    }

    /// Index of a required column, or an error naming the file and the missing column.
    pub(super) fn require(&self, name: &str) -> Result<usize, TraceError> {
        self.col(name).ok_or_else(|| TraceError::Line {
            file: self.file.to_string(),
            line: self.first_line - 1,
            problem: format!("required column `{name}` is missing from the header"),
        })
    }

    /// A rough upper bound of the number of data rows, for `Vec::with_capacity`.
    pub(super) fn row_estimate(&self, min_row_bytes: usize) -> usize {
        self.body.len() / min_row_bytes.max(1) + 1
    }

    /// Call `f` on every non-blank data row in file order. A table without data rows is an error.
    pub(super) fn for_each_row<F>(&self, mut f: F) -> Result<(), TraceError>
    where
        F: FnMut(&Row<'_, 'a>) -> Result<(), TraceError>,
    {
        let mut fields: Vec<&'a str> = Vec::with_capacity(self.header.len());
        let (body, bytes) = (self.body, self.body.as_bytes());
        let mut line = self.first_line;
        let mut rows = 0usize;
        let mut i = 0;
        // One pass over the bytes: `,` ends a value, `\n` a line (both ASCII, so every slice
        // below falls on a character boundary), found 8 bytes at a time.
        while i < bytes.len() {
            fields.clear();
            let mut start = i;
            loop {
                let j = next_delimiter(bytes, i);
                if j < bytes.len() && bytes[j] == b',' {
                    fields.push(&body[start..j]);
                    i = j + 1;
                    start = i;
                    continue;
                }
                let last = &body[start..j];
                fields.push(last.strip_suffix('\r').unwrap_or(last));
                i = j + 1;
                break;
            }
            if fields.len() == 1 && fields[0].trim_ascii().is_empty() {
                line += 1;
                continue;
            }
            if fields.len() != self.header.len() {
                return Err(TraceError::Line {
                    file: self.file.to_string(),
                    line,
                    problem: format!("{} values, but the header has {} columns", fields.len(), self.header.len()),
                });
            }
            f(&Row { table: self, line, fields: &fields })?;
            rows += 1;
            line += 1;
        }
        if rows == 0 {
            return Err(TraceError::File { file: self.file.to_string(), problem: "empty file: no data rows".into() });
        }
        Ok(())
    }
}

/// One data row: its line number and its raw values.
pub(crate) struct Row<'t, 'a> {
    table: &'t Table<'a>,
    pub line: u64,
    fields: &'t [&'a str],
}

impl<'a> Row<'_, 'a> {
    /// An error at column `col` of this row.
    pub(super) fn err(&self, col: usize, problem: impl Into<String>) -> TraceError {
        TraceError::At {
            file: self.table.file.to_string(),
            line: self.line,
            col: col + 1,
            column: self.table.header[col].to_string(),
            problem: problem.into(),
        }
    }

    /// The trimmed raw value of column `col`.
    #[inline]
    pub(super) fn raw(&self, col: usize) -> &'a str {
        self.fields[col].trim_ascii()
    }

    /// A non-empty id.
    #[inline]
    pub(super) fn id(&self, col: usize) -> Result<&'a str, TraceError> {
        let v = self.raw(col);
        if v.is_empty() {
            return Err(self.err(col, "empty id"));
        }
        Ok(v)
    }

    /// A required finite number.
    #[inline]
    pub(super) fn num(&self, col: usize) -> Result<f64, TraceError> {
        if let Some(x) = parse_plain_decimal(self.raw(col).as_bytes()) {
            return Ok(x);
        }
        self.num_general(col)
    }

    /// [`Self::num`] for values off the fast path (and the errors).
    #[cold]
    fn num_general(&self, col: usize) -> Result<f64, TraceError> {
        match self.opt_num(col)? {
            Some(v) => Ok(v),
            None => Err(self.err(col, "empty value: a number is required")),
        }
    }

    /// An optional finite number: empty = `None`.
    #[inline]
    pub(super) fn opt_num(&self, col: usize) -> Result<Option<f64>, TraceError> {
        let v = self.raw(col);
        if v.is_empty() {
            return Ok(None);
        }
        if let Some(x) = parse_plain_decimal(v.as_bytes()) {
            return Ok(Some(x));
        }
        match v.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(Some(x)),
            Ok(_) => Err(self.err(col, format!("{v:?} is not a finite number"))),
            Err(_) => Err(self.err(col, format!("{v:?} is not a number"))),
        }
    }

    /// An optional column's optional number (`None` when the column is absent or the value empty).
    #[inline]
    pub(super) fn opt_col_num(&self, col: Option<usize>) -> Result<Option<f64>, TraceError> {
        match col {
            Some(c) => self.opt_num(c),
            None => Ok(None),
        }
    }
}

/// Exact powers of ten up to 10¹⁵ (all exactly representable as `f64`).
const POW10: [f64; 16] = [1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15];

/// `[-]d*[.d*]` with 1–15 digits in all, converted exactly; `None` for anything else (which
/// `str::parse` then handles or rejects).
#[inline]
fn parse_plain_decimal(b: &[u8]) -> Option<f64> {
    let (neg, digits) = match b.first()? {
        b'-' => (true, &b[1..]),
        _ => (false, b),
    };
    // 15 digits and a dot at most: anything longer has a 16th digit or a second non-digit.
    if digits.len() > 16 {
        return None;
    }
    let (mut m, mut dot) = (0u64, usize::MAX);
    for (k, &c) in digits.iter().enumerate() {
        let d = c.wrapping_sub(b'0');
        if d < 10 {
            m = m * 10 + u64::from(d);
        } else if c == b'.' && dot == usize::MAX {
            dot = k;
        } else {
            return None;
        }
    }
    let (n_digits, frac) =
        if dot == usize::MAX { (digits.len(), 0) } else { (digits.len() - 1, digits.len() - 1 - dot) };
    if n_digits == 0 || n_digits > 15 {
        return None;
    }
    let x = m as f64 / POW10[frac];
    Some(if neg { -x } else { x })
}

/// Index of the first `,` or `\n` in `bytes[i..]` (or `bytes.len()`), 8 bytes per step: a byte
/// equal to the target is a zero byte of `word ^ target×0x01…01`, and the lowest flag of the
/// classic zero-byte test `(v − 0x01…01) & !v & 0x80…80` is exact (false flags only appear
/// above a true zero byte).
#[inline]
fn next_delimiter(bytes: &[u8], mut i: usize) -> usize {
    const LO: u64 = 0x0101_0101_0101_0101;
    const HI: u64 = 0x8080_8080_8080_8080;
    while let Some(chunk) = bytes.get(i..i + 8) {
        let Ok(arr) = <[u8; 8]>::try_from(chunk) else { break };
        let w = u64::from_le_bytes(arr);
        let (c, n) = (w ^ (LO * u64::from(b',')), w ^ (LO * u64::from(b'\n')));
        let flags = ((c.wrapping_sub(LO) & !c) | (n.wrapping_sub(LO) & !n)) & HI;
        if flags != 0 {
            return i + (flags.trailing_zeros() / 8) as usize;
        }
        i += 8;
    }
    while i < bytes.len() && bytes[i] != b',' && bytes[i] != b'\n' {
        i += 1;
    }
    i
}

#[cfg(test)]
mod tests {
    use super::{next_delimiter, parse_plain_decimal};

    #[test]
    fn next_delimiter_equals_the_byte_scan() {
        let text = b"0.002789,uav-01,gnd-01,-72\r\n,,\n\nabcdefghijklmnopq,r\n\xc3\xa9t\xc3\xa9,\x80\x81\x82\x83\x84\x85\x86\x87\x88,1";
        for i in 0..=text.len() {
            let want = (i..text.len()).find(|&k| text[k] == b',' || text[k] == b'\n').unwrap_or(text.len());
            assert_eq!(next_delimiter(text, i), want, "from {i}");
        }
    }

    #[test]
    fn fast_path_is_bit_identical_to_str_parse() {
        let cases = [
            "0",
            "-0",
            "-68",
            "0.087639",
            "123456789012345",
            "-1.5",
            "1.",
            ".5",
            "0.1",
            "0.30000000000000",
            "16.083819",
            "-35.508391",
            "99999.9999999999",
            "4.000000000000001",
        ];
        for s in cases {
            let want: f64 = s.parse().unwrap();
            match parse_plain_decimal(s.as_bytes()) {
                Some(x) => assert_eq!(x.to_bits(), want.to_bits(), "{s}"),
                None => assert!(s.len() > 15, "{s} should take the fast path"),
            }
        }
        let long = "1".repeat(40);
        for s in ["", "-", ".", "1e5", "+1", "1.2.3", "nan", "inf", "1,5", "12345678901234567", &long] {
            assert_eq!(parse_plain_decimal(s.as_bytes()), None, "{s}");
        }
        // A pseudo-random sweep of 6-decimal values like the simulator writes.
        let mut x = 0x2545f4914f6cdd1du64;
        for _ in 0..100_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let s = format!("{}", ((x % 2_000_000_000) as f64 - 1e9) / 1e6);
            let want: f64 = s.parse().unwrap();
            if let Some(v) = parse_plain_decimal(s.as_bytes()) {
                assert_eq!(v.to_bits(), want.to_bits(), "{s}");
            }
        }
    }
}

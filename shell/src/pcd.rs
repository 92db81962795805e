//! PCD (Point Cloud Data, v0.7 as PCL writes it) reader for `x y z` clouds.
//!
//! Accepts `DATA ascii` and `DATA binary`; the `x`, `y`, `z` fields must be `TYPE F` with
//! `SIZE 4` or `8` and `COUNT 1`; other fields are skipped. `binary_compressed` is refused.
//! Every error names the line (header, ASCII data) or byte offset (binary data) and what was
//! wrong. (The `pcd-rs` crate reads these files too, but its errors carry neither.)

use std::fmt;

/// What went wrong, and where.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PcdError {
    /// A header line is malformed or inconsistent.
    Header {
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        what: String,
    },
    /// A required header key never appeared.
    MissingKey(&'static str),
    /// An ASCII data line is malformed.
    Ascii {
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        what: String,
    },
    /// Binary data ended early.
    Truncated {
        /// Byte offset where the point data starts.
        offset: usize,
        /// Bytes of point data needed.
        needed: usize,
        /// Bytes present.
        got: usize,
    },
}

impl fmt::Display for PcdError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PcdError::Header { line, what } => write!(f, "line {line}: {what}"),
            PcdError::MissingKey(k) => write!(f, "header: missing {k}"),
            PcdError::Ascii { line, what } => write!(f, "line {line}: {what}"),
            PcdError::Truncated { offset, needed, got } => write!(
                f,
                "byte offset {offset}: binary point data truncated: {needed} bytes needed, {got} present"
            ),
        }
    }
}

impl std::error::Error for PcdError {}

#[derive(Clone, Copy, PartialEq)]
enum Data {
    Ascii,
    Binary,
}

#[derive(Clone, Copy)]
struct XyzLayout {
    /// Per axis: (token index for ASCII, byte offset for binary, size 4 or 8).
    axes: [(usize, usize, usize); 3],
}

fn header_err(line: usize, what: impl Into<String>) -> PcdError {
    PcdError::Header { line, what: what.into() }
}

/// Parses a whole PCD file into sensor-frame points (NaN points are kept: the core counts
/// and drops them).
///
/// # Errors
/// A [`PcdError`] naming the line or byte offset.
pub fn parse(bytes: &[u8]) -> Result<Vec<[f32; 3]>, PcdError> {
    let mut fields: Option<(usize, Vec<String>)> = None;
    let mut sizes: Option<(usize, Vec<usize>)> = None;
    let mut types: Option<(usize, Vec<String>)> = None;
    let mut counts: Option<(usize, Vec<usize>)> = None;
    let mut width = None;
    let mut height = None;
    let mut points = None;
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let data = loop {
        if pos >= bytes.len() {
            return Err(PcdError::MissingKey("DATA"));
        }
        let end = bytes[pos..].iter().position(|b| *b == b'\n').map_or(bytes.len(), |e| pos + e);
        line_no += 1;
        let raw = &bytes[pos..end];
        pos = (end + 1).min(bytes.len());
        let line = std::str::from_utf8(raw)
            .map_err(|_| header_err(line_no, "header line is not UTF-8 text"))?
            .trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or_default();
        let rest: Vec<&str> = it.collect();
        let nums = |what: &str| -> Result<Vec<usize>, PcdError> {
            rest.iter()
                .map(|t| {
                    t.parse::<usize>()
                        .map_err(|_| header_err(line_no, format!("{what}: '{t}' is not a count")))
                })
                .collect()
        };
        match key {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => fields = Some((line_no, rest.iter().map(|s| s.to_string()).collect())),
            "SIZE" => sizes = Some((line_no, nums("SIZE")?)),
            "TYPE" => types = Some((line_no, rest.iter().map(|s| s.to_string()).collect())),
            "COUNT" => counts = Some((line_no, nums("COUNT")?)),
            "WIDTH" => width = Some(single(&nums("WIDTH")?, line_no, "WIDTH")?),
            "HEIGHT" => height = Some(single(&nums("HEIGHT")?, line_no, "HEIGHT")?),
            "POINTS" => points = Some((line_no, single(&nums("POINTS")?, line_no, "POINTS")?)),
            "DATA" => match rest.as_slice() {
                ["ascii"] => break Data::Ascii,
                ["binary"] => break Data::Binary,
                ["binary_compressed"] => {
                    return Err(header_err(
                        line_no,
                        "DATA binary_compressed is not supported (use ascii or binary)",
                    ))
                }
                _ => {
                    return Err(header_err(
                        line_no,
                        format!("DATA '{}' is not ascii or binary", rest.join(" ")),
                    ))
                }
            },
            other => return Err(header_err(line_no, format!("unknown header key '{other}'"))),
        }
    };
    let data_line = line_no;
    let (fl, fields) = fields.ok_or(PcdError::MissingKey("FIELDS"))?;
    let (sl, sizes) = sizes.ok_or(PcdError::MissingKey("SIZE"))?;
    let (tl, types) = types.ok_or(PcdError::MissingKey("TYPE"))?;
    let counts = match counts {
        Some((cl, c)) if c.len() != fields.len() => {
            return Err(header_err(
                cl,
                format!("COUNT has {} entries for {} FIELDS", c.len(), fields.len()),
            ))
        }
        Some((_, c)) => c,
        None => vec![1; fields.len()],
    };
    if sizes.len() != fields.len() {
        return Err(header_err(
            sl,
            format!("SIZE has {} entries for {} FIELDS", sizes.len(), fields.len()),
        ));
    }
    if types.len() != fields.len() {
        return Err(header_err(
            tl,
            format!("TYPE has {} entries for {} FIELDS", types.len(), fields.len()),
        ));
    }
    let (pl, n) = points.ok_or(PcdError::MissingKey("POINTS"))?;
    if let (Some(w), Some(h)) = (width, height) {
        if w.checked_mul(h) != Some(n) {
            return Err(header_err(pl, format!("POINTS {n} is not WIDTH {w} x HEIGHT {h}")));
        }
    }
    let mut layout = XyzLayout { axes: [(0, 0, 0); 3] };
    for (a, name) in ["x", "y", "z"].iter().enumerate() {
        let i = fields
            .iter()
            .position(|f| f == name)
            .ok_or_else(|| header_err(fl, format!("FIELDS has no '{name}'")))?;
        if types[i] != "F" || !(sizes[i] == 4 || sizes[i] == 8) || counts[i] != 1 {
            return Err(header_err(
                tl,
                format!(
                    "field '{name}' must be TYPE F, SIZE 4 or 8, COUNT 1 (is {} {} {})",
                    types[i], sizes[i], counts[i]
                ),
            ));
        }
        let token: usize = counts[..i].iter().sum();
        let offset: usize = sizes[..i].iter().zip(&counts[..i]).map(|(s, c)| s * c).sum();
        layout.axes[a] = (token, offset, sizes[i]);
    }
    let tokens: usize = counts.iter().sum();
    let record: usize = sizes.iter().zip(&counts).map(|(s, c)| s * c).sum();
    match data {
        Data::Ascii => parse_ascii(&bytes[pos..], data_line, n, tokens, &layout),
        Data::Binary => parse_binary(bytes, pos, n, record, &layout),
    }
}

fn single(v: &[usize], line: usize, key: &str) -> Result<usize, PcdError> {
    match v {
        [x] => Ok(*x),
        _ => Err(header_err(line, format!("{key} takes one number"))),
    }
}

fn parse_ascii(
    body: &[u8],
    data_line: usize,
    n: usize,
    tokens: usize,
    layout: &XyzLayout,
) -> Result<Vec<[f32; 3]>, PcdError> {
    let text = std::str::from_utf8(body).map_err(|e| PcdError::Ascii {
        line: data_line + 1 + body[..e.valid_up_to()].iter().filter(|b| **b == b'\n').count(),
        what: "data is not UTF-8 text".into(),
    })?;
    let mut out = Vec::with_capacity(n.min(1 << 24));
    let mut last_line = data_line;
    for (k, line) in text.lines().enumerate() {
        let line_no = data_line + 1 + k;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        last_line = line_no;
        if out.len() == n {
            return Err(PcdError::Ascii {
                line: line_no,
                what: format!("more points than POINTS {n}"),
            });
        }
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != tokens {
            return Err(PcdError::Ascii {
                line: line_no,
                what: format!("{} values, the header says {tokens}", toks.len()),
            });
        }
        let mut p = [0.0f32; 3];
        for (a, (ti, _, _)) in layout.axes.iter().enumerate() {
            let t = toks[*ti];
            p[a] = t.parse::<f64>().map_err(|_| PcdError::Ascii {
                line: line_no,
                what: format!("value {} ('{t}') is not a number", ti + 1),
            })? as f32;
        }
        out.push(p);
    }
    if out.len() != n {
        return Err(PcdError::Ascii {
            line: last_line,
            what: format!("{} points, the header says POINTS {n}", out.len()),
        });
    }
    Ok(out)
}

fn parse_binary(
    bytes: &[u8],
    start: usize,
    n: usize,
    record: usize,
    layout: &XyzLayout,
) -> Result<Vec<[f32; 3]>, PcdError> {
    let needed = n.saturating_mul(record);
    let got = bytes.len().saturating_sub(start);
    if got < needed {
        return Err(PcdError::Truncated { offset: start, needed, got });
    }
    let mut out = Vec::with_capacity(n);
    for rec in bytes[start..start + needed].chunks_exact(record.max(1)) {
        let mut p = [0.0f32; 3];
        for (a, (_, off, size)) in layout.axes.iter().enumerate() {
            let b = &rec[*off..*off + *size];
            p[a] = if *size == 4 {
                f32::from_le_bytes([b[0], b[1], b[2], b[3]])
            } else {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
            };
        }
        out.push(p);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEAD: &str = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\n";

    #[test]
    fn ascii_and_binary_agree() {
        let a = format!("{HEAD}DATA ascii\n1 2 3\nnan 0.5 -1e-3\n");
        let pa = parse(a.as_bytes()).unwrap();
        assert_eq!(pa[0], [1.0, 2.0, 3.0]);
        assert!(pa[1][0].is_nan());
        let mut b = format!("{HEAD}DATA binary\n").into_bytes();
        for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0] {
            b.extend(v.to_le_bytes());
        }
        assert_eq!(parse(&b).unwrap(), vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    }

    #[test]
    fn errors_name_the_place() {
        let e = parse(format!("{HEAD}DATA ascii\n1 2 3\n1 x 3\n").as_bytes()).unwrap_err();
        assert_eq!(e.to_string(), "line 11: value 2 ('x') is not a number");
        let e = parse(format!("{HEAD}DATA ascii\n1 2 3\n").as_bytes()).unwrap_err();
        assert!(e.to_string().contains("1 points, the header says POINTS 2"), "{e}");
        let mut b = format!("{HEAD}DATA binary\n").into_bytes();
        let off = b.len();
        b.extend([0u8; 13]);
        assert_eq!(
            parse(&b).unwrap_err(),
            PcdError::Truncated { offset: off, needed: 24, got: 13 }
        );
        let e = parse(b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n")
            .unwrap_err();
        assert_eq!(e.to_string(), "line 2: FIELDS has no 'z'");
        let e = parse(format!("{HEAD}DATA binary_compressed\n").as_bytes()).unwrap_err();
        assert!(e.to_string().starts_with("line 9: DATA binary_compressed"));
        assert_eq!(parse(b"VERSION 0.7\n").unwrap_err(), PcdError::MissingKey("DATA"));
        let e = parse(b"VERSION 0.7\nFOO 1\n").unwrap_err();
        assert_eq!(e.to_string(), "line 2: unknown header key 'FOO'");
    }
}

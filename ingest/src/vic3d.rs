//! Vic-3D point-cloud CSV exports.
//!
//! One header row of (usually double-quoted) names, then one row per DIC control point.
//! Columns are found by name after stripping quotes and spaces, and case matters: `x`, `y`
//! are the control point's pixel in the left image, `X`, `Y`, `Z` its world position in mm,
//! `sigma` the correlation confidence (negative = not correlated). Other columns are ignored.
//! Comma, semicolon or tab separated; CRLF line ends and a UTF-8 byte-order mark are accepted.

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

use crate::error::{IngestError, Limits, Result};

/// The points of one surface that survived the checks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// World X, Y (mm).
    pub xy: Vec<[f64; 2]>,
    /// World Z (mm).
    pub z: Vec<f64>,
    /// Left-image pixel (x, y) of each point, when the file has those columns.
    pub pixel: Option<Vec<[f64; 2]>>,
    /// Data rows in the file.
    pub rows: usize,
    /// Rows dropped because sigma was negative, NaN or infinite.
    pub uncorrelated: usize,
    /// Rows dropped because they lie outside the region of interest.
    pub outside: usize,
}

/// What to keep while reading.
#[derive(Debug, Clone, Copy)]
pub struct ReadOptions {
    /// Keep points with X in [x0, x1] and Y in [y0, y1] (mm); `None` keeps all.
    pub keep_mm: Option<[f64; 4]>,
    /// Fail when the file has no `x`, `y` pixel columns.
    pub need_pixels: bool,
}

struct Columns {
    x_mm: usize,
    y_mm: usize,
    z_mm: usize,
    sigma: Option<usize>,
    pixel: Option<(usize, usize)>,
    count: usize,
    delimiter: u8,
}

fn text_err(path: &Path, line: usize, column: usize, msg: impl Into<String>) -> IngestError {
    IngestError::Text {
        path: path.to_path_buf(),
        line,
        column,
        msg: msg.into(),
    }
}

fn clean_name(raw: &str) -> String {
    raw.chars()
        .filter(|c| *c != '"' && !c.is_whitespace())
        .collect()
}

fn parse_header(path: &Path, header: &str) -> Result<Columns> {
    let delimiter = [b',', b';', b'\t']
        .into_iter()
        .max_by_key(|d| header.bytes().filter(|b| b == d).count())
        .unwrap_or(b',');
    let names: Vec<String> = header.split(delimiter as char).map(clean_name).collect();
    let mut index: HashMap<&str, usize> = HashMap::new();
    for (k, name) in names.iter().enumerate() {
        if name.is_empty() {
            continue;
        }
        if index.insert(name.as_str(), k).is_some() {
            return Err(text_err(
                path,
                1,
                column_of(header, delimiter, k),
                format!("column \"{name}\" appears twice in the header"),
            ));
        }
    }
    let need = |name: &str| -> Result<usize> {
        index.get(name).copied().ok_or_else(|| {
            let hint = names
                .iter()
                .find(|n| n.eq_ignore_ascii_case(name))
                .map(|n| {
                    format!(" (found \"{n}\": names are case-sensitive, x/y are pixels, X/Y/Z mm)")
                })
                .unwrap_or_default();
            // A header can have a million columns: list the first few, not all.
            const LISTED: usize = 20;
            let mut listed = names[..names.len().min(LISTED)].join(", ");
            if names.len() > LISTED {
                listed += &format!(", ... ({} columns in all)", names.len());
            }
            text_err(
                path,
                1,
                1,
                format!("missing required column \"{name}\"{hint}; the header has: {listed}"),
            )
        })
    };
    let x_mm = need("X")?;
    let y_mm = need("Y")?;
    let z_mm = need("Z")?;
    let pixel = match (index.get("x"), index.get("y")) {
        (Some(&a), Some(&b)) => Some((a, b)),
        _ => None,
    };
    Ok(Columns {
        x_mm,
        y_mm,
        z_mm,
        sigma: index.get("sigma").copied(),
        pixel,
        count: names.len(),
        delimiter,
    })
}

/// 1-based character column where field `k` of `line` starts.
fn column_of(line: &str, delimiter: u8, k: usize) -> usize {
    if k == 0 {
        return 1;
    }
    let mut seen = 0;
    for (pos, b) in line.bytes().enumerate() {
        if b == delimiter {
            seen += 1;
            if seen == k {
                return line[..=pos].chars().count() + 1;
            }
        }
    }
    line.chars().count() + 1
}

/// One parsed data row.
#[derive(Clone, Copy)]
struct Row {
    line: usize,
    x: f64,
    y: f64,
    z: f64,
    px: f64,
    py: f64,
    correlated: bool,
}

fn parse_field(
    path: &Path,
    line_no: usize,
    line: &str,
    cols: &Columns,
    k: usize,
    name: &str,
    field: &str,
) -> Result<f64> {
    let t = field.trim().trim_matches('"').trim();
    // Rust's parser takes "NaN", "inf", "infinity" in any case, as exports write them.
    t.parse::<f64>().map_err(|_| {
        let shown = if t.is_empty() {
            "an empty cell".to_string()
        } else {
            format!("\"{t}\"")
        };
        text_err(
            path,
            line_no,
            column_of(line, cols.delimiter, k),
            format!("column \"{name}\": expected a number, found {shown}"),
        )
    })
}

fn parse_row(path: &Path, line_no: usize, line: &str, cols: &Columns) -> Result<Row> {
    let fields: Vec<&str> = line.split(cols.delimiter as char).collect();
    if fields.len() < cols.count {
        return Err(text_err(
            path,
            line_no,
            line.chars().count() + 1,
            format!(
                "row has {} fields, the header has {}",
                fields.len(),
                cols.count
            ),
        ));
    }
    let get = |k: usize, name: &str| parse_field(path, line_no, line, cols, k, name, fields[k]);
    let sigma = match cols.sigma {
        Some(k) => get(k, "sigma")?,
        None => 0.0,
    };
    let correlated = sigma.is_finite() && sigma >= 0.0;
    let (x, y, z) = (
        get(cols.x_mm, "X")?,
        get(cols.y_mm, "Y")?,
        get(cols.z_mm, "Z")?,
    );
    if correlated {
        for (v, name, k) in [
            (x, "X", cols.x_mm),
            (y, "Y", cols.y_mm),
            (z, "Z", cols.z_mm),
        ] {
            if !v.is_finite() {
                return Err(text_err(
                    path,
                    line_no,
                    column_of(line, cols.delimiter, k),
                    format!(
                        "column \"{name}\" is {v} on a point whose sigma ({sigma}) says it correlated"
                    ),
                ));
            }
        }
    }
    let (px, py) = match cols.pixel {
        Some((a, b)) => (get(a, "x")?, get(b, "y")?),
        None => (f64::NAN, f64::NAN),
    };
    Ok(Row {
        line: line_no,
        x,
        y,
        z,
        px,
        py,
        correlated,
    })
}

/// Reads and checks one Vic-3D CSV. Errors name the file, and the line and column for
/// anything wrong in the text.
pub fn read_csv(path: &Path, opts: &ReadOptions, limits: &Limits) -> Result<PointCloud> {
    let meta = std::fs::metadata(path).map_err(|e| IngestError::io(path, e))?;
    if meta.len() > limits.max_text_bytes {
        return Err(IngestError::Limits {
            path: path.to_path_buf(),
            msg: format!(
                "file is {} bytes, more than {}",
                meta.len(),
                limits.max_text_bytes
            ),
        });
    }
    let bytes = std::fs::read(path).map_err(|e| IngestError::io(path, e))?;
    parse_csv(path, &bytes, opts)
}

/// [`read_csv`] on bytes already in memory (`path` only names them in errors).
pub fn parse_csv(path: &Path, bytes: &[u8], opts: &ReadOptions) -> Result<PointCloud> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let (line, column) = crate::manifest::line_col(
            &String::from_utf8_lossy(&bytes[..e.valid_up_to()]),
            e.valid_up_to(),
        );
        text_err(path, line, column, "not UTF-8 text")
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(IngestError::format(
            path,
            "empty file: expected a header row and data rows",
        ));
    }
    let header_end = text.find('\n').unwrap_or(text.len());
    let header = text[..header_end].trim_end_matches('\r');
    let cols = parse_header(path, header)?;
    if opts.need_pixels && cols.pixel.is_none() {
        return Err(text_err(
            path,
            1,
            1,
            "missing pixel columns \"x\" and \"y\" (needed to register the camera image)",
        ));
    }
    let body = &text[(header_end + 1).min(text.len())..];

    // Split the body into chunks on line boundaries and parse them in parallel; each chunk
    // knows its first line number so errors point at the right place.
    let chunk_target = (body.len() / (4 * rayon::current_num_threads().max(1))).max(1 << 16);
    let mut chunks: Vec<(usize, &str)> = Vec::new();
    let mut start = 0;
    let mut line_no = 2;
    while start < body.len() {
        let mut end = (start + chunk_target).min(body.len());
        if end < body.len() {
            // Search bytes: `end` may fall inside a multi-byte character, a '\n' never does.
            end = body.as_bytes()[end..]
                .iter()
                .position(|&b| b == b'\n')
                .map_or(body.len(), |p| end + p + 1);
        }
        let chunk = &body[start..end];
        chunks.push((line_no, chunk));
        line_no += chunk.bytes().filter(|&b| b == b'\n').count();
        start = end;
    }
    let parsed: Vec<Vec<Row>> = chunks
        .par_iter()
        .map(|&(first, chunk)| {
            let mut rows = Vec::with_capacity(chunk.len() / 40);
            for (k, line) in chunk.split('\n').enumerate() {
                let line = line.trim_end_matches('\r');
                if line.trim().is_empty() {
                    continue;
                }
                rows.push(parse_row(path, first + k, line, &cols)?);
            }
            Ok(rows)
        })
        // Gather all chunks first so the error reported is the first bad line, not whichever
        // chunk failed first.
        .collect::<Vec<Result<_>>>()
        .into_iter()
        .collect::<Result<_>>()?;
    let rows: Vec<Row> = parsed.into_iter().flatten().collect();
    if rows.is_empty() {
        return Err(IngestError::format(
            path,
            "header only: the file has no data rows",
        ));
    }

    let mut cloud = PointCloud {
        rows: rows.len(),
        pixel: cols.pixel.map(|_| Vec::with_capacity(rows.len())),
        ..PointCloud::default()
    };
    cloud.xy.reserve(rows.len());
    cloud.z.reserve(rows.len());
    let mut first_line: HashMap<(u64, u64), usize> = HashMap::with_capacity(rows.len());
    for r in &rows {
        if !r.correlated {
            cloud.uncorrelated += 1;
            continue;
        }
        if let Some(prev) = first_line.insert((r.x.to_bits(), r.y.to_bits()), r.line) {
            return Err(text_err(
                path,
                r.line,
                1,
                format!(
                    "duplicate point: X = {}, Y = {} was already given on line {prev}",
                    r.x, r.y
                ),
            ));
        }
        if let Some([x0, x1, y0, y1]) = opts.keep_mm
            && !(r.x >= x0 && r.x <= x1 && r.y >= y0 && r.y <= y1)
        {
            cloud.outside += 1;
            continue;
        }
        cloud.xy.push([r.x, r.y]);
        cloud.z.push(r.z);
        if let Some(p) = cloud.pixel.as_mut() {
            p.push([r.px, r.py]);
        }
    }
    if cloud.uncorrelated == cloud.rows {
        return Err(IngestError::format(
            path,
            format!(
                "no correlated points: all {} rows have sigma < 0 (or NaN)",
                cloud.rows
            ),
        ));
    }
    if cloud.xy.len() < 3 {
        return Err(IngestError::format(
            path,
            format!(
                "only {} correlated points inside the region of interest ({} outside it); check the manifest's region",
                cloud.xy.len(),
                cloud.outside
            ),
        ));
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    const OPTS: ReadOptions = ReadOptions {
        keep_mm: None,
        need_pixels: false,
    };

    fn parse(text: &str) -> Result<PointCloud> {
        parse_csv(Path::new("s.csv"), text.as_bytes(), &OPTS)
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    const GOOD: &str = "\"Z\",\"x\",\"Y\",\"sigma\",\"X\",\"y\"\n\
                        0.01,27,1.5,0.01,2.5,30\n\
                        0.02,32,1.5,0.01,2.75,30\n\
                        0.03,27,1.75,-1,0,35\n\
                        0.04,32,1.75,0.02,2.75,35\n";

    #[test]
    fn columns_by_name_and_sigma_drops() {
        let c = parse(GOOD).unwrap();
        assert_eq!(c.rows, 4);
        assert_eq!(c.uncorrelated, 1);
        assert_eq!(c.xy, vec![[2.5, 1.5], [2.75, 1.5], [2.75, 1.75]]);
        assert_eq!(c.z, vec![0.01, 0.02, 0.04]);
        assert_eq!(c.pixel.unwrap()[2], [32.0, 35.0]);
    }

    #[test]
    fn real_export_variations() {
        // BOM, CRLF, spaces after separators, extra columns, a different order, blank tail.
        let text = "\u{feff}\"sigma\", \"W\", \"X\", \"Y\", \"Z\", \"x\", \"y\"\r\n\
                    0.01, 9, 2.5, 1.5, 0.01, 27, 30\r\n\
                    0.01, 9, 2.75, 1.5, 0.02, 32, 30\r\n\
                    0.02, 9, 2.75, 1.75, 0.04, 32, 35\r\n\r\n";
        let c = parse(text).unwrap();
        assert_eq!(c.z, vec![0.01, 0.02, 0.04]);
        assert_eq!(c.xy[1], [2.75, 1.5]);
        let semi = "X;Y;Z;sigma\n1;1;0.5;0\n2;1;0.25;0\n1;2;0.125;0\n";
        assert_eq!(parse(semi).unwrap().z, vec![0.5, 0.25, 0.125]);
        let nan_sigma =
            "X,Y,Z,sigma\n1,1,0.5,0\n2,1,0.25,0\n1,2,0.125,0\n3,3,0.1,NaN\n4,4,0.1,inf\n";
        assert_eq!(parse(nan_sigma).unwrap().uncorrelated, 2);
    }

    #[test]
    fn missing_column_is_named() {
        let e = err("\"X\",\"Y\",\"sigma\"\n1,2,0\n");
        assert!(
            e.starts_with("s.csv:1:1: missing required column \"Z\""),
            "{e}"
        );
        let e = err("\"X\",\"Y\",\"z\"\n1,2,0\n");
        assert!(e.contains("found \"z\": names are case-sensitive"), "{e}");
    }

    #[test]
    fn non_numeric_cell_has_line_and_column() {
        let text = GOOD.replace("0.02,32,1.5", "0.02,32,abc");
        let e = err(&text);
        assert_eq!(
            e,
            "s.csv:3:9: column \"Y\": expected a number, found \"abc\""
        );
        let text = GOOD.replace("0.04,32,1.75,0.02", "0.04,32,,0.02");
        assert!(
            err(&text)
                .starts_with("s.csv:5:9: column \"Y\": expected a number, found an empty cell")
        );
    }

    #[test]
    fn first_bad_line_wins_across_parallel_chunks() {
        // Bad rows far apart land in different parse chunks; the earlier one must be reported
        // every time, whichever chunk finishes first.
        let mut text = String::from("X,Y,Z,sigma\n");
        for i in 0..60_000 {
            let z = match i {
                20_000 => "bad".to_string(),
                50_000 => "worse".to_string(),
                _ => format!("{}", i as f64 * 1e-6),
            };
            text.push_str(&format!("{},{},{z},0.01\n", i % 300, i / 300));
        }
        for _ in 0..8 {
            assert!(err(&text).starts_with("s.csv:20002:"), "{}", err(&text));
        }
    }

    #[test]
    fn empty_header_only_and_all_uncorrelated() {
        assert!(err("").contains("empty file"));
        assert!(err("\u{feff}\r\n").contains("empty file"));
        assert!(err("\"X\",\"Y\",\"Z\",\"sigma\"\r\n").contains("header only"));
        let e = err("X,Y,Z,sigma\n0,0,0,-1\n0,0,0,-1\n");
        assert!(e.contains("no correlated points: all 2 rows"), "{e}");
    }

    #[test]
    fn nan_coordinates_on_correlated_points_are_refused() {
        let e = err("X,Y,Z,sigma\n1,1,0.5,0\n2,1,NaN,0.01\n1,2,0.1,0\n");
        assert_eq!(
            e,
            "s.csv:3:5: column \"Z\" is NaN on a point whose sigma (0.01) says it correlated"
        );
        let e = err("X,Y,Z,sigma\n1,1,0.5,0\n2,inf,0.1,0.01\n1,2,0.1,0\n");
        assert!(e.starts_with("s.csv:3:3: column \"Y\" is inf"), "{e}");
        // NaN on an uncorrelated point is what some exports write: dropped, not an error.
        assert_eq!(
            parse("X,Y,Z,sigma\n1,1,0.5,0\n2,1,0.1,0\n1,2,0.1,0\nNaN,NaN,NaN,-1\n")
                .unwrap()
                .uncorrelated,
            1
        );
    }

    #[test]
    fn duplicates_and_short_rows() {
        let e = err("X,Y,Z\n1,1,0.5\n2,1,0.25\n1,1,0.125\n");
        assert_eq!(
            e,
            "s.csv:4:1: duplicate point: X = 1, Y = 1 was already given on line 2"
        );
        let e = err("X,Y,Z\n1,1,0.5\n2,1\n");
        assert!(
            e.starts_with("s.csv:3:4: row has 2 fields, the header has 3"),
            "{e}"
        );
    }

    #[test]
    fn region_crop_and_all_outside() {
        let opts = ReadOptions {
            keep_mm: Some([2.6, 10.0, 0.0, 10.0]),
            need_pixels: false,
        };
        let text = "X,Y,Z\n1,1,0.5\n3,1,0.25\n3,2,0.125\n4,1,0.1\n";
        let c = parse_csv(Path::new("s.csv"), text.as_bytes(), &opts).unwrap();
        assert_eq!((c.xy.len(), c.outside), (3, 1));
        let opts = ReadOptions {
            keep_mm: Some([50.0, 60.0, 50.0, 60.0]),
            need_pixels: false,
        };
        let e = parse_csv(Path::new("s.csv"), text.as_bytes(), &opts)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("only 0 correlated points inside the region of interest (4 outside"),
            "{e}"
        );
    }

    #[test]
    fn pixels_required_for_registration() {
        let opts = ReadOptions {
            keep_mm: None,
            need_pixels: true,
        };
        let e = parse_csv(Path::new("s.csv"), b"X,Y,Z\n1,1,0\n", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing pixel columns"), "{e}");
    }

    #[test]
    fn chunked_parse_keeps_line_numbers() {
        let mut text = String::from("X,Y,Z\n");
        for k in 0..40_000 {
            text.push_str(&format!("{k},0.5,0.001\n"));
        }
        text.push_str("1e9,0.5,oops\n");
        let e = err(&text);
        assert!(e.starts_with("s.csv:40002:"), "{e}");
    }
}

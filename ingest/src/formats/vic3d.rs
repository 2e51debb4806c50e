//! Point-cloud exports of stereo DIC: Vic-3D CSV, DICe solution files, ARAMIS point tables.
//!
//! A header row of (often double-quoted) names, then one row per DIC control point. The
//! header is found by its names, so lines before it (an object name, DICe's `***` preamble,
//! ARAMIS's `#` comments) are skipped. Columns are found by name, case kept, with an optional
//! unit in brackets (`"X [mm]"`); lengths in m, cm, um or in are converted to mm and any other
//! unit of a coordinate is refused. Separators: comma, semicolon, tab or spaces; with a
//! separator other than a comma, decimal commas (`1,234`) are read too. UTF-8 with or without
//! a byte-order mark (other 8-bit text is read as Latin-1), LF, CRLF or CR line ends.
//!
//! | format | coordinates (mm) | displacements | confidence | left-image pixel |
//! | --- | --- | --- | --- | --- |
//! | Vic-3D | `X`, `Y`, `Z` | `U`, `V`, `W` | `sigma` (< 0: not correlated) | `x`, `y` |
//! | DICe | `MODEL_COORDINATES_X/Y/Z` | `MODEL_DISPLACEMENT_X/Y/Z` | `SIGMA` (-1: failed) | `COORDINATE_X/Y` |
//! | ARAMIS | `x_undef`, `y_undef`, `z_undef` | none | NaN coordinates: invalid | none |

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

pub use crate::manifest::{Coordinates, OutlierPolicy, PointFormat};

use crate::error::{IngestError, Limits, Result};

/// The points of one surface that survived the checks.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// World X, Y (mm).
    pub xy: Vec<[f64; 2]>,
    /// World Z (mm).
    pub z: Vec<f64>,
    /// Correlation confidence of each point; NaN when the export has none (ARAMIS).
    pub sigma: Vec<f64>,
    /// Left-image pixel (x, y) of each point, when the file has those columns.
    pub pixel: Option<Vec<[f64; 2]>>,
    /// Data rows in the file.
    pub rows: usize,
    /// Rows dropped as not correlated (sigma negative, NaN or infinite; ARAMIS: NaN).
    pub uncorrelated: usize,
    /// Rows dropped because they lie outside the region of interest.
    pub outside: usize,
    /// Correlated rows dropped for a non-finite or implausible coordinate
    /// ([`OutlierPolicy::Drop`]).
    pub outliers: usize,
    /// The format the file was read as (never [`PointFormat::Auto`]).
    pub format: PointFormat,
}

impl PointCloud {
    /// Removes the points whose `drop` is true.
    pub fn drop_points(&mut self, drop: &[bool]) {
        fn filter<T>(v: &mut Vec<T>, drop: &[bool]) {
            let mut d = drop.iter();
            v.retain(|_| !d.next().copied().unwrap_or(false));
        }
        filter(&mut self.xy, drop);
        filter(&mut self.z, drop);
        filter(&mut self.sigma, drop);
        if let Some(p) = self.pixel.as_mut() {
            filter(p, drop);
        }
    }
}

/// What to keep while reading.
#[derive(Debug, Clone, Copy)]
pub struct ReadOptions {
    /// Keep points with X in [x0, x1] and Y in [y0, y1] (mm); `None` keeps all.
    pub keep_mm: Option<[f64; 4]>,
    /// Fail when the file has no pixel columns.
    pub need_pixels: bool,
}

/// How to read a file: which exporter, which coordinates, what counts as absurd.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointRules {
    pub format: PointFormat,
    pub coordinates: Coordinates,
    pub outliers: OutlierPolicy,
    pub z_range: ZRange,
}

/// Heights a surface point may plausibly have.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ZRange {
    /// `[lo, hi]` in mm.
    Within([f64; 2]),
    /// The median height of the correlated points in the region, plus or minus this (mm).
    AboutMedian(f64),
}

impl Default for PointRules {
    fn default() -> Self {
        PointRules {
            format: PointFormat::Auto,
            coordinates: Coordinates::AsExported,
            outliers: OutlierPolicy::Error,
            z_range: ZRange::AboutMedian(50.0),
        }
    }
}

/// The column names of one exporter.
struct Spec {
    format: PointFormat,
    /// The manifest's name for it.
    key: &'static str,
    label: &'static str,
    xyz: [&'static str; 3],
    displacement: Option<[&'static str; 3]>,
    sigma: Option<&'static str>,
    pixel: Option<[&'static str; 2]>,
    /// Invalid points are written with NaN coordinates rather than flagged by a confidence.
    nan_is_invalid: bool,
}

const SPECS: [Spec; 3] = [
    Spec {
        format: PointFormat::Vic3d,
        key: "vic3d",
        label: "Vic-3D",
        xyz: ["X", "Y", "Z"],
        displacement: Some(["U", "V", "W"]),
        sigma: Some("sigma"),
        pixel: Some(["x", "y"]),
        nan_is_invalid: false,
    },
    Spec {
        format: PointFormat::Dice,
        key: "dice",
        label: "DICe",
        xyz: [
            "MODEL_COORDINATES_X",
            "MODEL_COORDINATES_Y",
            "MODEL_COORDINATES_Z",
        ],
        displacement: Some([
            "MODEL_DISPLACEMENT_X",
            "MODEL_DISPLACEMENT_Y",
            "MODEL_DISPLACEMENT_Z",
        ]),
        sigma: Some("SIGMA"),
        pixel: Some(["COORDINATE_X", "COORDINATE_Y"]),
        nan_is_invalid: false,
    },
    Spec {
        format: PointFormat::Aramis,
        key: "aramis",
        label: "ARAMIS",
        xyz: ["x_undef", "y_undef", "z_undef"],
        displacement: None,
        sigma: None,
        pixel: None,
        nan_is_invalid: true,
    },
];

/// Lines searched for the header row.
const HEADER_SEARCH_LINES: usize = 200;
/// Characters of the file's own text an error message may quote.
const QUOTE_CHARS: usize = 48;

/// A number as `%g` prints it: six significant digits, an exponent outside 1e-4..1e6.
pub(crate) fn num(v: f64) -> String {
    if !v.is_finite() || v == 0.0 {
        return format!("{v}");
    }
    let sci = format!("{v:.5e}");
    let (mantissa, exp) = sci.split_once('e').unwrap_or((&sci, "0"));
    let exp: i32 = exp.parse().unwrap_or(0);
    let trim = |s: &str| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s.to_string()
        }
    };
    if (-4..6).contains(&exp) {
        let decimals = (5 - exp).max(0) as usize;
        trim(&format!("{v:.decimals$}"))
    } else {
        format!("{}e{exp}", trim(mantissa))
    }
}

/// The first `QUOTE_CHARS` characters of `s`, with an ellipsis when there was more.
fn excerpt(s: &str) -> String {
    let mut chars = s.chars();
    let head: String = chars.by_ref().take(QUOTE_CHARS).collect();
    if chars.next().is_some() {
        format!("{head}…")
    } else {
        head
    }
}

fn text_err(path: &Path, line: usize, column: usize, msg: impl Into<String>) -> IngestError {
    IngestError::Text {
        path: path.to_path_buf(),
        line,
        column,
        msg: msg.into(),
    }
}

/// How fields are separated.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Delim {
    Char(char),
    /// Runs of spaces or tabs (DICe's default).
    Space,
}

impl Delim {
    fn detect(header: &str) -> Delim {
        [',', ';', '\t']
            .into_iter()
            .map(|d| (header.matches(d).count(), d))
            .filter(|&(n, _)| n > 0)
            .max_by_key(|&(n, _)| n)
            .map_or(Delim::Space, |(_, d)| Delim::Char(d))
    }

    fn split<'a>(self, line: &'a str, out: &mut Vec<&'a str>) {
        out.clear();
        match self {
            Delim::Char(c) => out.extend(line.split(c)),
            Delim::Space => out.extend(line.split_whitespace()),
        }
    }

    /// Byte offset where field `k` of `line` starts (the line's end past the last field).
    fn field_start(self, line: &str, k: usize) -> usize {
        let mut seen = 0;
        match self {
            Delim::Char(c) => {
                if k == 0 {
                    return 0;
                }
                for (pos, ch) in line.char_indices() {
                    if ch == c {
                        seen += 1;
                        if seen == k {
                            return pos + ch.len_utf8();
                        }
                    }
                }
            }
            Delim::Space => {
                let mut in_field = false;
                for (pos, ch) in line.char_indices() {
                    if ch.is_whitespace() {
                        in_field = false;
                    } else if !in_field {
                        if seen == k {
                            return pos;
                        }
                        seen += 1;
                        in_field = true;
                    }
                }
            }
        }
        line.len()
    }
}

/// 1-based character column where field `k` of `line` starts.
fn column_of(line: &str, delim: Delim, k: usize) -> usize {
    line[..delim.field_start(line, k)].chars().count() + 1
}

/// A header name split into its name and its bracketed unit: `"X [mm]"` -> (`X`, `mm`).
fn split_name(raw: &str) -> (&str, Option<&str>) {
    let t = raw.trim().trim_matches('"').trim();
    for (open, close) in [('[', ']'), ('(', ')')] {
        if let Some(inner) = t.strip_suffix(close)
            && let Some(at) = inner.rfind(open)
        {
            let name = inner[..at].trim().trim_matches('"').trim();
            if !name.is_empty() {
                return (name, Some(inner[at + 1..].trim()));
            }
        }
    }
    (t, None)
}

/// A coordinate column: its index, and the factor and divisor that take it to mm (a divisor
/// for micrometres, so `62.5` um is exactly 0.0625 mm).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Coord {
    index: usize,
    mul: f64,
    div: f64,
}

impl Coord {
    fn new(index: usize, unit: Option<&str>) -> Option<Coord> {
        let (mul, div) = match unit.map(str::to_lowercase).as_deref() {
            None | Some("mm") => (1.0, 1.0),
            Some("cm") => (10.0, 1.0),
            Some("m") => (1000.0, 1.0),
            Some("um" | "µm" | "μm" | "micron" | "microns") => (1.0, 1000.0),
            Some("in" | "inch") => (25.4, 1.0),
            Some(_) => return None,
        };
        Some(Coord { index, mul, div })
    }

    fn mm(&self, v: f64) -> f64 {
        v * self.mul / self.div
    }
}

struct Columns {
    spec: &'static Spec,
    delim: Delim,
    decimal_comma: bool,
    /// Header names as written (units included), for messages.
    names: Vec<String>,
    xyz: [Coord; 3],
    displacement: Option<[Coord; 3]>,
    sigma: Option<usize>,
    pixel: Option<(usize, usize)>,
}

/// One header candidate: a line's names under its own separator.
struct Candidate<'a> {
    line_no: usize,
    line: &'a str,
    /// Bytes of `line` before the names (an ARAMIS `#`).
    skip: usize,
    delim: Delim,
    names: Vec<&'a str>,
}

impl<'a> Candidate<'a> {
    fn new(line_no: usize, line: &'a str) -> Option<Candidate<'a>> {
        let body = line.trim_start_matches('\u{feff}');
        let lead = body.trim_start();
        if lead.is_empty() || lead.starts_with("***") {
            return None;
        }
        let names_text = lead.strip_prefix('#').unwrap_or(lead);
        let delim = Delim::detect(names_text);
        let mut names = Vec::new();
        delim.split(names_text, &mut names);
        Some(Candidate {
            line_no,
            line,
            skip: line.len() - names_text.len(),
            delim,
            names,
        })
    }

    fn find(&self, name: &str) -> Vec<usize> {
        (0..self.names.len())
            .filter(|&k| split_name(self.names[k]).0 == name)
            .collect()
    }

    fn matches(&self, spec: &Spec) -> usize {
        spec.xyz.iter().filter(|n| !self.find(n).is_empty()).count()
    }

    fn column(&self, k: usize) -> usize {
        let before = self.line[..self.skip].trim_start_matches('\u{feff}');
        before.chars().count() + column_of(&self.line[self.skip..], self.delim, k)
    }

    fn shown_names(&self) -> String {
        let names: Vec<&str> = self.names.iter().map(|n| split_name(n).0).collect();
        excerpt(&names.join(", "))
    }
}

fn specs_for(format: PointFormat) -> &'static [Spec] {
    match SPECS.iter().position(|s| s.format == format) {
        Some(k) => &SPECS[k..=k],
        None => &SPECS,
    }
}

/// Finds the header row among the first lines and maps its columns; also returns the byte
/// offset where the data rows start.
fn find_header(path: &Path, text: &str, rules: &PointRules) -> Result<(Columns, usize)> {
    let specs = specs_for(rules.format);
    // The line that came closest, for the message when none matches.
    let mut best: Option<(usize, Candidate, &'static Spec)> = None;
    let mut offset = 0;
    let mut first_line: Option<&str> = None;
    for (k, raw) in text
        .split_inclusive('\n')
        .take(HEADER_SEARCH_LINES)
        .enumerate()
    {
        let line = raw.trim_end_matches(['\n', '\r']);
        offset += raw.len();
        let shown = line.trim_start_matches('\u{feff}');
        if first_line.is_none() && !shown.trim().is_empty() {
            first_line = Some(shown);
        }
        let Some(cand) = Candidate::new(k + 1, line) else {
            continue;
        };
        let mut top: Option<(usize, &'static Spec)> = None;
        for spec in specs {
            let n = cand.matches(spec);
            if n == spec.xyz.len() {
                return Ok((columns(path, &cand, spec, rules)?, offset));
            }
            if top.is_none_or(|(t, _)| n > t) {
                top = Some((n, spec));
            }
        }
        if let Some((n, spec)) = top
            && n > best.as_ref().map_or(0, |b| b.0)
        {
            best = Some((n, cand, spec));
        }
    }
    if let Some((_, cand, spec)) = best {
        let missing = spec
            .xyz
            .iter()
            .find(|n| cand.find(n).is_empty())
            .copied()
            .unwrap_or_default();
        let hint = cand
            .names
            .iter()
            .map(|n| split_name(n).0)
            .find(|n| n.eq_ignore_ascii_case(missing))
            .map(|n| {
                let pixels = match spec.pixel {
                    Some([px, py]) => format!(", {px}/{py} are pixels"),
                    None => String::new(),
                };
                format!(
                    " (found \"{}\": names are case-sensitive{pixels})",
                    excerpt(n)
                )
            })
            .unwrap_or_default();
        return Err(text_err(
            path,
            cand.line_no,
            1,
            format!(
                "missing required column \"{missing}\" of a {} export{hint}; the header has: {}",
                spec.label,
                cand.shown_names()
            ),
        ));
    }
    let expected: Vec<String> = specs
        .iter()
        .map(|s| format!("{} ({})", s.label, s.xyz.join(", ")))
        .collect();
    let forced = if rules.format == PointFormat::Auto {
        String::new()
    } else {
        format!(" as files.format = \"{}\" says", specs[0].key)
    };
    Err(text_err(
        path,
        1,
        1,
        format!(
            "no header row in the first {HEADER_SEARCH_LINES} lines: expected the columns of a {} export{forced}; the file starts \"{}\"",
            expected.join(" or "),
            excerpt(first_line.unwrap_or_default())
        ),
    ))
}

/// Maps the columns `spec` needs in the header `cand`.
fn columns(
    path: &Path,
    cand: &Candidate,
    spec: &'static Spec,
    rules: &PointRules,
) -> Result<Columns> {
    let err = |k: usize, msg: String| text_err(path, cand.line_no, cand.column(k), msg);
    let one = |name: &str| -> Result<Option<usize>> {
        match cand.find(name).as_slice() {
            [] => Ok(None),
            [k] => Ok(Some(*k)),
            [_, k, ..] => Err(err(
                *k,
                format!("column \"{name}\" appears twice in the header"),
            )),
        }
    };
    let coord = |name: &str| -> Result<Option<Coord>> {
        let Some(k) = one(name)? else {
            return Ok(None);
        };
        let unit = split_name(cand.names[k]).1;
        Coord::new(k, unit).map(Some).ok_or_else(|| {
            err(
                k,
                format!(
                    "column \"{name}\" is in \"{}\", not a length unit this reader converts to mm (mm, cm, m, um, in)",
                    excerpt(unit.unwrap_or_default())
                ),
            )
        })
    };
    let mut xyz = [Coord {
        index: 0,
        mul: 1.0,
        div: 1.0,
    }; 3];
    for (c, name) in xyz.iter_mut().zip(spec.xyz) {
        // find_header only calls this when all three are present
        *c = coord(name)?.ok_or_else(|| err(0, format!("missing column \"{name}\"")))?;
    }
    let displacement = match (rules.coordinates, spec.displacement) {
        (Coordinates::AsExported, _) => None,
        (Coordinates::Deformed, None) => {
            return Err(err(
                0,
                format!(
                    "files.coordinates = \"deformed\" needs displacement columns, and {} point exports have none; export the deformed stage's coordinates instead",
                    spec.label
                ),
            ));
        }
        (Coordinates::Deformed, Some(names)) => {
            let mut d = xyz;
            let mut missing = Vec::new();
            for (c, name) in d.iter_mut().zip(names) {
                match coord(name)? {
                    Some(found) => *c = found,
                    None => missing.push(format!("\"{name}\"")),
                }
            }
            if !missing.is_empty() {
                return Err(err(
                    0,
                    format!(
                        "files.coordinates = \"deformed\" adds the displacements {} to {}, but the header has no {}; the header has: {}",
                        names.join(", "),
                        spec.xyz.join(", "),
                        missing.join(", "),
                        cand.shown_names()
                    ),
                ));
            }
            Some(d)
        }
    };
    let sigma = match spec.sigma {
        Some(name) => one(name)?,
        None => None,
    };
    let pixel = match spec.pixel {
        Some([px, py]) => match (one(px)?, one(py)?) {
            (Some(a), Some(b)) => Some((a, b)),
            _ => None,
        },
        None => None,
    };
    Ok(Columns {
        spec,
        delim: cand.delim,
        decimal_comma: cand.delim != Delim::Char(','),
        names: cand
            .names
            .iter()
            .map(|n| n.trim().trim_matches('"').trim().to_string())
            .collect(),
        xyz,
        displacement,
        sigma,
        pixel,
    })
}

/// Parses a number; with `decimal_comma`, `1,25` reads as 1.25.
fn parse_number(t: &str, decimal_comma: bool) -> Option<f64> {
    if let Ok(v) = t.parse::<f64>() {
        return Some(v);
    }
    if decimal_comma && t.contains(',') {
        return t.replace(',', ".").parse().ok();
    }
    None
}

/// What the checks made of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    Correlated,
    /// Flagged by the export as not correlated.
    Invalid,
    /// A correlated point with a non-finite coordinate: axis 0..3, and whether the fault is
    /// in the displacement column.
    NonFinite {
        axis: usize,
        displacement: bool,
    },
}

/// One parsed data row.
#[derive(Debug, Clone, Copy)]
struct Row {
    line: usize,
    x: f64,
    y: f64,
    z: f64,
    sigma: f64,
    px: f64,
    py: f64,
    state: State,
}

struct RowParser<'a> {
    path: &'a Path,
    cols: &'a Columns,
    /// The header's field count: a row with fewer is cut short.
    count: usize,
}

impl RowParser<'_> {
    fn field(&self, line_no: usize, line: &str, fields: &[&str], k: usize) -> Result<f64> {
        let t = fields[k].trim().trim_matches('"').trim();
        // Rust's parser takes "NaN", "inf", "infinity" in any case, as exports write them.
        parse_number(t, self.cols.decimal_comma).ok_or_else(|| {
            let shown = if t.is_empty() {
                "an empty cell".to_string()
            } else {
                format!("\"{}\"", excerpt(t))
            };
            text_err(
                self.path,
                line_no,
                column_of(line, self.cols.delim, k),
                format!(
                    "column \"{}\": expected a number, found {shown}",
                    excerpt(&self.cols.names[k])
                ),
            )
        })
    }

    fn row<'a>(&self, line_no: usize, line: &'a str, fields: &mut Vec<&'a str>) -> Result<Row> {
        let cols = self.cols;
        cols.delim.split(line, fields);
        if fields.len() < self.count {
            return Err(text_err(
                self.path,
                line_no,
                line.chars().count() + 1,
                format!(
                    "row has {} fields, the header has {}",
                    fields.len(),
                    self.count
                ),
            ));
        }
        let get = |k: usize| self.field(line_no, line, fields, k);
        let sigma = match cols.sigma {
            Some(k) => get(k)?,
            None => f64::NAN,
        };
        let mut p = [0.0; 3];
        for (v, c) in p.iter_mut().zip(cols.xyz) {
            *v = c.mm(get(c.index)?);
        }
        let flagged = cols.sigma.is_some() && !(sigma.is_finite() && sigma >= 0.0);
        let invalid = cols.spec.nan_is_invalid && p.iter().any(|v| v.is_nan());
        let mut state = if flagged || invalid {
            State::Invalid
        } else {
            State::Correlated
        };
        if let Some(axis) = p.iter().position(|v| !v.is_finite())
            && state == State::Correlated
        {
            state = State::NonFinite {
                axis,
                displacement: false,
            };
        }
        if let Some(d) = cols.displacement {
            for (axis, c) in d.iter().enumerate() {
                let u = c.mm(get(c.index)?);
                p[axis] += u;
                if state == State::Correlated && !p[axis].is_finite() {
                    state = State::NonFinite {
                        axis,
                        displacement: !u.is_finite(),
                    };
                }
            }
        }
        let (px, py) = match cols.pixel {
            Some((a, b)) => (get(a)?, get(b)?),
            None => (f64::NAN, f64::NAN),
        };
        Ok(Row {
            line: line_no,
            x: p[0],
            y: p[1],
            z: p[2],
            sigma,
            px,
            py,
            state,
        })
    }
}

/// UTF-8 (or Latin-1) text with LF line ends, or why the bytes are not a text export.
fn decode<'a>(path: &Path, bytes: &'a [u8]) -> Result<Cow<'a, str>> {
    let head = &bytes[..bytes.len().min(512)];
    let utf16 = head.starts_with(&[0xff, 0xfe]) || head.starts_with(&[0xfe, 0xff]) || {
        // ASCII text in UTF-16 without a byte-order mark: every other byte NUL.
        let nul_at = |parity: usize| {
            head.iter()
                .skip(parity)
                .step_by(2)
                .filter(|&&b| b == 0)
                .count()
        };
        head.len() >= 4 && (nul_at(0) * 4 >= head.len() || nul_at(1) * 4 >= head.len())
    };
    if utf16 {
        return Err(IngestError::format(
            path,
            "UTF-16 is not supported, save as UTF-8",
        ));
    }
    if head.contains(&0) {
        return Err(IngestError::format(
            path,
            "binary data (NUL bytes), not a text export",
        ));
    }
    let text = match std::str::from_utf8(bytes) {
        Ok(s) => Cow::Borrowed(s),
        // Exports from Windows installs write their units (µm) in Latin-1.
        Err(_) => Cow::Owned(bytes.iter().map(|&b| b as char).collect()),
    };
    // Old Mac line ends: CR only.
    if text.contains('\r') && !text.contains('\n') {
        return Ok(Cow::Owned(text.replace('\r', "\n")));
    }
    Ok(text)
}

/// The text of 1-based line `line_no`, without its line end.
fn nth_line(text: &str, line_no: usize) -> &str {
    text.split('\n')
        .nth(line_no.saturating_sub(1))
        .unwrap_or_default()
        .trim_end_matches('\r')
}

/// Reads and checks one point-cloud export with the default rules (format by header,
/// coordinates as exported, absurd values an error).
pub fn read_csv(path: &Path, opts: &ReadOptions, limits: &Limits) -> Result<PointCloud> {
    read_points(path, opts, &PointRules::default(), limits)
}

/// [`read_csv`] on bytes already in memory (`path` only names them in errors).
pub fn parse_csv(path: &Path, bytes: &[u8], opts: &ReadOptions) -> Result<PointCloud> {
    parse_points(path, bytes, opts, &PointRules::default())
}

/// Reads and checks one point-cloud export. Errors name the file, and the line and column
/// for anything wrong in the text.
pub fn read_points(
    path: &Path,
    opts: &ReadOptions,
    rules: &PointRules,
    limits: &Limits,
) -> Result<PointCloud> {
    let bytes = limits.read_file(path)?;
    parse_points(path, &bytes, opts, rules)
}

/// [`read_points`] on bytes already in memory (`path` only names them in errors).
pub fn parse_points(
    path: &Path,
    bytes: &[u8],
    opts: &ReadOptions,
    rules: &PointRules,
) -> Result<PointCloud> {
    let text = decode(path, bytes)?;
    let text: &str = &text;
    if text.trim().trim_start_matches('\u{feff}').trim().is_empty() {
        return Err(IngestError::format(
            path,
            "empty file: expected a header row and data rows",
        ));
    }
    let (cols, body_start) = find_header(path, text, rules)?;
    if opts.need_pixels && cols.pixel.is_none() {
        let msg = match cols.spec.pixel {
            Some([px, py]) => format!(
                "missing pixel columns \"{px}\" and \"{py}\" (needed to register the camera image)"
            ),
            None => format!(
                "{} point exports carry no image pixel columns, needed to register the camera image; give files.mask instead",
                cols.spec.label
            ),
        };
        return Err(text_err(path, 1, 1, msg));
    }
    let header_line = text[..body_start].matches('\n').count();
    let rows = parse_body(
        path,
        &text[body_start.min(text.len())..],
        header_line + 1,
        &cols,
    )?;
    if rows.is_empty() {
        return Err(IngestError::format(
            path,
            "header only: the file has no data rows",
        ));
    }
    collect(path, text, &rows, &cols, opts, rules)
}

/// Parses the data rows in parallel chunks; each chunk knows its first line number so errors
/// point at the right place.
fn parse_body(path: &Path, body: &str, first_line: usize, cols: &Columns) -> Result<Vec<Row>> {
    let chunk_target = (body.len() / (4 * rayon::current_num_threads().max(1))).max(1 << 16);
    let mut chunks: Vec<(usize, &str)> = Vec::new();
    let mut start = 0;
    let mut line_no = first_line;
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
    let parser = RowParser {
        path,
        cols,
        count: cols.names.len(),
    };
    let parsed: Vec<Vec<Row>> = chunks
        .par_iter()
        .map(|&(first, chunk)| {
            let mut rows = Vec::with_capacity(chunk.len() / 40);
            let mut fields = Vec::with_capacity(parser.count);
            for (k, line) in chunk.split('\n').enumerate() {
                let line = line.trim_end_matches('\r');
                let lead = line.trim_start();
                // blank lines, and comments in the formats that write them
                if lead.is_empty() || lead.starts_with('#') || lead.starts_with("***") {
                    continue;
                }
                rows.push(parser.row(first + k, line, &mut fields)?);
            }
            Ok(rows)
        })
        // Gather all chunks first so the error reported is the first bad line, not whichever
        // chunk failed first.
        .collect::<Vec<Result<_>>>()
        .into_iter()
        .collect::<Result<_>>()?;
    Ok(parsed.into_iter().flatten().collect())
}

/// The median of `v` (which it reorders); NaN when empty.
pub(crate) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The error for a correlated row with a non-finite coordinate, naming the column at fault.
fn non_finite(
    path: &Path,
    text: &str,
    cols: &Columns,
    r: &Row,
    axis: usize,
    displacement: bool,
) -> IngestError {
    let c = match (displacement, cols.displacement) {
        (true, Some(d)) => d[axis],
        _ => cols.xyz[axis],
    };
    let line = nth_line(text, r.line);
    let mut fields = Vec::new();
    cols.delim.split(line, &mut fields);
    let value = fields
        .get(c.index)
        .and_then(|f| parse_number(f.trim().trim_matches('"').trim(), cols.decimal_comma))
        .unwrap_or(f64::NAN);
    let why = if cols.sigma.is_some() {
        format!(
            "on a point whose sigma ({}) says it correlated",
            num(r.sigma)
        )
    } else {
        "on a valid point".to_string()
    };
    let converted = if value.is_finite() {
        " (not finite in mm, with any displacement added)"
    } else {
        ""
    };
    text_err(
        path,
        r.line,
        column_of(line, cols.delim, c.index),
        format!(
            "column \"{}\" is {} {why}{converted}",
            excerpt(&cols.names[c.index]),
            num(value)
        ),
    )
}

/// The plausible heights `[lo, hi]` for these rows, and where they come from.
fn z_bounds(range: ZRange, rows: &[&Row]) -> (f64, f64, String) {
    match range {
        ZRange::Within([lo, hi]) => (
            lo,
            hi,
            format!("files.plausible_z_mm = [{}, {}]", num(lo), num(hi)),
        ),
        ZRange::AboutMedian(half) => {
            let mut z: Vec<f64> = rows.iter().map(|r| r.z).collect();
            let m = median(&mut z);
            (
                m - half,
                m + half,
                format!("the median height {} mm +- {} mm", num(m), num(half)),
            )
        }
    }
}

/// Applies the checks that need every row: duplicates, the region, plausible heights.
fn collect(
    path: &Path,
    text: &str,
    rows: &[Row],
    cols: &Columns,
    opts: &ReadOptions,
    rules: &PointRules,
) -> Result<PointCloud> {
    let mut cloud = PointCloud {
        rows: rows.len(),
        format: cols.spec.format,
        ..PointCloud::default()
    };
    let field_col = |line: usize, k: usize| column_of(nth_line(text, line), cols.delim, k);
    let mut kept: Vec<&Row> = Vec::with_capacity(rows.len());
    let mut first_line: HashMap<(u64, u64), usize> = HashMap::with_capacity(rows.len());
    for r in rows {
        match r.state {
            State::Invalid => {
                cloud.uncorrelated += 1;
                continue;
            }
            State::NonFinite { axis, displacement } => {
                if rules.outliers == OutlierPolicy::Drop {
                    cloud.outliers += 1;
                    continue;
                }
                return Err(non_finite(path, text, cols, r, axis, displacement));
            }
            State::Correlated => {}
        }
        if let Some(prev) = first_line.insert((r.x.to_bits(), r.y.to_bits()), r.line) {
            return Err(text_err(
                path,
                r.line,
                1,
                format!(
                    "duplicate point: X = {}, Y = {} was already given on line {prev}",
                    num(r.x),
                    num(r.y)
                ),
            ));
        }
        if let Some([x0, x1, y0, y1]) = opts.keep_mm
            && !(r.x >= x0 && r.x <= x1 && r.y >= y0 && r.y <= y1)
        {
            cloud.outside += 1;
            continue;
        }
        kept.push(r);
    }
    let (lo, hi, about) = z_bounds(rules.z_range, &kept);
    cloud.xy.reserve(kept.len());
    cloud.z.reserve(kept.len());
    cloud.sigma.reserve(kept.len());
    let mut pixel = cols.pixel.map(|_| Vec::with_capacity(kept.len()));
    for r in kept {
        if !(r.z >= lo && r.z <= hi) {
            if rules.outliers == OutlierPolicy::Drop {
                cloud.outliers += 1;
                continue;
            }
            return Err(text_err(
                path,
                r.line,
                field_col(r.line, cols.xyz[2].index),
                format!(
                    "Z = {} mm is outside the plausible heights [{}, {}] mm ({about}); not a surface point: fix the export, set files.plausible_z_mm, or files.outliers = \"drop\" to drop such points",
                    num(r.z),
                    num(lo),
                    num(hi)
                ),
            ));
        }
        cloud.xy.push([r.x, r.y]);
        cloud.z.push(r.z);
        cloud.sigma.push(r.sigma);
        if let Some(p) = pixel.as_mut() {
            p.push([r.px, r.py]);
        }
    }
    cloud.pixel = pixel;
    if cloud.uncorrelated == cloud.rows {
        return Err(IngestError::format(
            path,
            format!(
                "no correlated points: all {} rows are flagged as not correlated ({})",
                cloud.rows,
                if cols.spec.nan_is_invalid {
                    "NaN coordinates"
                } else {
                    "sigma < 0 or NaN"
                }
            ),
        ));
    }
    if cloud.xy.len() < 3 {
        return Err(IngestError::format(
            path,
            format!(
                "only {} correlated points inside the region of interest ({} outside it, {} dropped as outliers); check the manifest's region",
                cloud.xy.len(),
                cloud.outside,
                cloud.outliers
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
    fn numbers_print_like_percent_g() {
        for (v, want) in [
            (1e308, "1e308"),
            (-4.42238e-05, "-4.42238e-5"),
            (0.01, "0.01"),
            (2.5, "2.5"),
            (-0.0001, "-0.0001"),
            (0.00001, "1e-5"),
            (123456.7, "123457"),
            (999999.7, "1e6"),
            (1234567.0, "1.23457e6"),
            (0.0, "0"),
            (f64::NAN, "NaN"),
            (f64::NEG_INFINITY, "-inf"),
        ] {
            assert_eq!(num(v), want, "{v:e}");
        }
    }

    #[test]
    fn header_names_units_and_separators() {
        assert_eq!(split_name(" \"X [mm]\""), ("X", Some("mm")));
        assert_eq!(split_name("\"sigma [pixel]\" "), ("sigma", Some("pixel")));
        assert_eq!(split_name(" x_undef [mm]"), ("x_undef", Some("mm")));
        assert_eq!(split_name("Z (um)"), ("Z", Some("um")));
        assert_eq!(split_name("[mm]"), ("[mm]", None));
        assert_eq!(split_name("\"Z\""), ("Z", None));
        assert_eq!(Delim::detect(" \"X\",  \"Y\",  \"Z\""), Delim::Char(','));
        assert_eq!(Delim::detect("\"X\";\"Y\";\"Z\""), Delim::Char(';'));
        assert_eq!(Delim::detect("X\tY\tZ"), Delim::Char('\t'));
        assert_eq!(Delim::detect("SUBSET_ID COORDINATE_X"), Delim::Space);
        assert_eq!(Delim::Space.field_start("  a  bb c", 1), 5);
        assert_eq!(Delim::Space.field_start("  a  bb c", 3), 9);
        assert_eq!(Delim::Char(';').field_start("a;b;c", 2), 4);
        assert_eq!(column_of("é,b", Delim::Char(','), 1), 3);
    }

    #[test]
    fn text_decoding() {
        let p = Path::new("t.csv");
        assert_eq!(decode(p, b"a\rb\r").unwrap(), "a\nb\n");
        assert_eq!(decode(p, b"a\r\nb").unwrap(), "a\r\nb");
        assert_eq!(decode(p, b"Z [\xb5m]").unwrap(), "Z [\u{b5}m]");
        let e = decode(p, b"II*\0\x08\0\0\0\x10\0\x01\x02\x03\x04\x05\x06\x07\x08")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "t.csv: binary data (NUL bytes), not a text export");
    }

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

    fn parse_with(text: &str, opts: &ReadOptions, rules: PointRules) -> Result<PointCloud> {
        parse_points(Path::new("s.csv"), text.as_bytes(), opts, &rules)
    }

    fn err_with(text: &str, opts: &ReadOptions, rules: PointRules) -> String {
        parse_with(text, opts, rules).unwrap_err().to_string()
    }

    #[test]
    fn excerpts_keep_48_characters() {
        // characters, not bytes: each of these is two bytes
        let e48 = "é".repeat(48);
        assert_eq!(excerpt(&e48), e48);
        assert_eq!(excerpt(&"é".repeat(49)), format!("{e48}…"));
        assert_eq!(excerpt(""), "");
    }

    #[test]
    fn the_most_frequent_separator_wins() {
        // a German header whose last name holds a comma
        assert_eq!(
            Delim::detect("X [mm];Y [mm];Z [mm];Note, 1"),
            Delim::Char(';')
        );
        assert_eq!(Delim::detect("X\tY\tZ\tNote, 1"), Delim::Char('\t'));
        assert_eq!(Delim::detect("X,Y,Z,a;b"), Delim::Char(','));
        // quotes around the name only, the unit after them
        assert_eq!(split_name("\"X\" [mm]"), ("X", Some("mm")));
        assert_eq!(split_name("Z [ um ]"), ("Z", Some("um")));
    }

    #[test]
    fn lengths_are_converted_to_mm() {
        let c =
            parse("X [cm],Y [m],Z [um],sigma\n1.25,0.5,62.5,0\n2.5,0.5,125,0\n1.25,0.25,-62.5,0\n")
                .unwrap();
        assert_eq!(c.xy, vec![[12.5, 500.0], [25.0, 500.0], [12.5, 250.0]]);
        assert_eq!(c.z, vec![0.0625, 0.125, -0.0625]);
        let c = parse("\"X [in]\",\"Y [MM]\",\"Z [µm]\"\n2,1,250\n1,1,250\n2,2,500\n").unwrap();
        assert_eq!(c.xy, vec![[50.8, 1.0], [25.4, 1.0], [50.8, 2.0]]);
        assert_eq!(c.z, vec![0.25, 0.25, 0.5]);
        assert_eq!(
            err("X,Y,Z [pixel]\n1,1,0\n"),
            "s.csv:1:5: column \"Z\" is in \"pixel\", not a length unit this reader converts to mm (mm, cm, m, um, in)"
        );
    }

    #[test]
    fn decimal_commas_with_every_other_separator() {
        for sep in [";", "\t", " "] {
            let text = "X;Y;Z;sigma\n1,5;2,25;0,125;0,01\n1,75;2,25;0,25;0,02\n1,5;2,5;-0,0625;0\n"
                .replace(';', sep);
            let c = parse(&text).unwrap();
            assert_eq!(c.xy, vec![[1.5, 2.25], [1.75, 2.25], [1.5, 2.5]], "{sep:?}");
            assert_eq!(c.z, vec![0.125, 0.25, -0.0625], "{sep:?}");
            assert_eq!(c.sigma, vec![0.01, 0.02, 0.0], "{sep:?}");
        }
    }

    #[test]
    fn the_header_may_be_on_line_200_but_not_201() {
        let rows = "1,1,0\n2,1,0\n1,2,oops\n";
        let text = format!("{}X,Y,Z\n{rows}", "Object 1\n".repeat(199));
        assert_eq!(
            err(&text),
            "s.csv:203:5: column \"Z\": expected a number, found \"oops\""
        );
        let text = format!("{}X,Y,Z\n{rows}", "Object 1\n".repeat(200));
        assert_eq!(
            err(&text),
            "s.csv:1:1: no header row in the first 200 lines: expected the columns of a Vic-3D (X, Y, Z) or DICe (MODEL_COORDINATES_X, MODEL_COORDINATES_Y, MODEL_COORDINATES_Z) or ARAMIS (x_undef, y_undef, z_undef) export; the file starts \"Object 1\""
        );
        // the closest line is the one named
        assert_eq!(
            err("Object 1\nX,Y,sigma\n1,2,3\n"),
            "s.csv:2:1: missing required column \"Z\" of a Vic-3D export; the header has: X, Y, sigma"
        );
        let dice = PointRules {
            format: PointFormat::Dice,
            ..PointRules::default()
        };
        assert_eq!(
            err_with("X,Y,Z\n1,1,0\n", &OPTS, dice),
            "s.csv:1:1: no header row in the first 200 lines: expected the columns of a DICe (MODEL_COORDINATES_X, MODEL_COORDINATES_Y, MODEL_COORDINATES_Z) export as files.format = \"dice\" says; the file starts \"X,Y,Z\""
        );
    }

    #[test]
    fn header_errors_point_at_the_field() {
        // the byte-order mark is no column; the second "Y" is the one at fault
        assert_eq!(
            err("\u{feff}X,Y,Z,Y\n1,1,1,1\n"),
            "s.csv:1:7: column \"Y\" appears twice in the header"
        );
        // the ARAMIS '#' counts: the field starts right after the third ';'
        assert_eq!(
            err("# ID; x_undef [mm]; y_undef [mm]; z_undef [km]\n1; 1; 1; 1\n"),
            "s.csv:1:34: column \"z_undef\" is in \"km\", not a length unit this reader converts to mm (mm, cm, m, um, in)"
        );
        // a coordinate written in lower case is most likely the pixel column
        assert_eq!(
            err("\"X\",\"Y\",\"z\"\n1,2,0\n"),
            "s.csv:1:1: missing required column \"Z\" of a Vic-3D export (found \"z\": names are case-sensitive, x/y are pixels); the header has: X, Y, z"
        );
    }

    #[test]
    fn deformed_coordinates_add_the_displacements() {
        let deformed = PointRules {
            coordinates: Coordinates::Deformed,
            ..PointRules::default()
        };
        let text = "X,Y,Z,U [um],V,W,sigma\n\
                    10,20,0.5,250,-0.5,0.0625,0.01\n\
                    11,20,0.5,-250,0.5,-0.125,0.01\n\
                    10,21,0.75,0,0,0.25,0.02\n\
                    0,0,0,NaN,NaN,NaN,-1\n";
        let c = parse_with(text, &OPTS, deformed).unwrap();
        assert_eq!(c.xy, vec![[10.25, 19.5], [10.75, 20.5], [10.0, 21.0]]);
        assert_eq!(c.z, vec![0.5625, 0.375, 1.0]);
        assert_eq!((c.rows, c.uncorrelated), (4, 1));
        // as exported: the reference shape
        assert_eq!(parse(text).unwrap().z, vec![0.5, 0.5, 0.75]);
        assert_eq!(
            err_with(
                "X,Y,Z,U,V,W,sigma\n1,1,0,0,0,0,0\n1,2,3,4,5,inf,0.01\n",
                &OPTS,
                deformed
            ),
            "s.csv:3:11: column \"W\" is inf on a point whose sigma (0.01) says it correlated"
        );
        assert_eq!(
            err_with("X,Y,Z,U,sigma\n1,1,0,0,0\n", &OPTS, deformed),
            "s.csv:1:1: files.coordinates = \"deformed\" adds the displacements U, V, W to X, Y, Z, but the header has no \"V\", \"W\"; the header has: X, Y, Z, U, sigma"
        );
        let e = err_with("x_undef;y_undef;z_undef\n1;1;0\n", &OPTS, deformed);
        assert!(
            e.starts_with("s.csv:1:1: files.coordinates = \"deformed\" needs displacement columns, and ARAMIS point exports have none"),
            "{e}"
        );
    }

    #[test]
    fn aramis_nan_coordinates_are_invalid_points() {
        let text = "# ID; x_undef [mm]; y_undef [mm]; z_undef [mm]\n\
                    1; 30,5; 40,25; -0,03125\n\
                    2; 30,75; 40,25; -0,0625\n\
                    3; 30,5; 40,5; NaN\n\
                    # a comment between the points\n\
                    4; NaN; NaN; NaN\n\
                    5; 30,75; 40,5; 0,125\n";
        let c = parse(text).unwrap();
        assert_eq!(c.format, PointFormat::Aramis);
        assert_eq!((c.rows, c.uncorrelated), (5, 2));
        assert_eq!(c.xy, vec![[30.5, 40.25], [30.75, 40.25], [30.75, 40.5]]);
        assert_eq!(c.z, vec![-0.03125, -0.0625, 0.125]);
        assert!(c.sigma.iter().all(|s| s.is_nan()) && c.pixel.is_none());
        // infinity is no ARAMIS marker of an invalid point
        assert_eq!(
            err("x_undef;y_undef;z_undef\n1;1;0\n2;-inf;0\n"),
            "s.csv:3:3: column \"y_undef\" is -inf on a valid point"
        );
    }

    #[test]
    fn comments_blank_lines_and_crlf_keep_lines_and_columns() {
        assert_eq!(
            err("X,Y,Z\r\n1,1,0.5\r\n\r\n# note\r\n*** end\r\n2,1,0.25\r\n2,1\r\n"),
            "s.csv:7:4: row has 2 fields, the header has 3"
        );
        // a separator after the last field, as some exports write: more fields than names
        let c = parse("X,Y,Z\n1,1,0.5,\n2,1,0.25,\n1,2,0.125,\n").unwrap();
        assert_eq!(c.z, vec![0.5, 0.25, 0.125]);
    }

    #[test]
    fn region_edges_are_inside() {
        let opts = ReadOptions {
            keep_mm: Some([1.0, 3.0, 10.0, 20.0]),
            need_pixels: false,
        };
        let text = "X,Y,Z\n1,15,0\n0.5,15,0\n3,15,0\n3.5,15,0\n2,10,0\n2,9.5,0\n2,20,0\n2,20.5,0\n";
        let c = parse_with(text, &opts, PointRules::default()).unwrap();
        assert_eq!(
            c.xy,
            vec![[1.0, 15.0], [3.0, 15.0], [2.0, 10.0], [2.0, 20.0]]
        );
        assert_eq!((c.rows, c.outside), (8, 4));
    }

    #[test]
    fn plausible_heights_include_their_ends() {
        let text = "X,Y,Z\n1,1,-0.5\n2,1,0.25\n1,2,0\n3,3,0.3\n4,4,-0.6\n";
        let within = PointRules {
            z_range: ZRange::Within([-0.5, 0.25]),
            ..PointRules::default()
        };
        assert_eq!(
            err_with(text, &OPTS, within),
            "s.csv:5:5: Z = 0.3 mm is outside the plausible heights [-0.5, 0.25] mm (files.plausible_z_mm = [-0.5, 0.25]); not a surface point: fix the export, set files.plausible_z_mm, or files.outliers = \"drop\" to drop such points"
        );
        let drop = PointRules {
            outliers: OutlierPolicy::Drop,
            ..within
        };
        let c = parse_with(text, &OPTS, drop).unwrap();
        assert_eq!((c.z, c.outliers), (vec![-0.5, 0.25, 0.0], 2));

        // The median of the points in the region (0.5), not of the whole file (0.75).
        let opts = ReadOptions {
            keep_mm: Some([0.0, 10.0, 0.0, 10.0]),
            need_pixels: false,
        };
        let text = "X,Y,Z\n1,1,0.5\n2,1,0.25\n3,1,0.75\n4,1,1\n5,1,0\n50,1,100\n";
        let about = PointRules {
            outliers: OutlierPolicy::Drop,
            z_range: ZRange::AboutMedian(0.25),
            ..PointRules::default()
        };
        let c = parse_with(text, &opts, about).unwrap();
        assert_eq!(c.z, vec![0.5, 0.25, 0.75]);
        assert_eq!((c.outside, c.outliers), (1, 2));
        let about = PointRules {
            outliers: OutlierPolicy::Error,
            ..about
        };
        let e = err_with(text, &opts, about);
        assert!(
            e.starts_with("s.csv:5:5: Z = 1 mm is outside the plausible heights [0.25, 0.75] mm (the median height 0.5 mm +- 0.25 mm)"),
            "{e}"
        );
    }

    #[test]
    fn three_points_are_the_fewest() {
        assert_eq!(
            err("X,Y,Z,sigma\n1,1,0,0\n2,1,0,0\n0,0,0,-1\n"),
            "s.csv: only 2 correlated points inside the region of interest (0 outside it, 0 dropped as outliers); check the manifest's region"
        );
        let c = parse("X,Y,Z,sigma\n1,1,0,0\n2,1,0,0\n3,1,0,0\n").unwrap();
        assert_eq!(c.xy, vec![[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]);
    }

    #[test]
    fn median_of_odd_counts_and_of_none() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [5.0, -1.0, 4.0, 2.0, 3.0]), 3.0);
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn utf16_is_told_apart_from_binary() {
        let utf16 = "u.csv: UTF-16 is not supported, save as UTF-8";
        let binary = "u.csv: binary data (NUL bytes), not a text export";
        let msg = |b: &[u8]| decode(Path::new("u.csv"), b).unwrap_err().to_string();
        assert_eq!(msg(b"\xff\xfeX\0,\0Y\0"), utf16);
        assert_eq!(msg(b"\xfe\xff\0X\0,\0Y"), utf16);
        assert_eq!(msg(b"X\0,\0Y\0\n\0"), utf16);
        assert_eq!(msg(b"\0X\0,\0Y\0\n"), utf16);
        // NULs in a quarter of the bytes read as UTF-16 without a byte-order mark; fewer, or
        // fewer than 4 bytes, as binary
        assert_eq!(msg(b"X\0Y\0abcd"), utf16);
        assert_eq!(msg(b"X\0Yabcde"), binary);
        assert_eq!(msg(b"a\0bc"), utf16);
        assert_eq!(msg(b"a\0b"), binary);
    }

    #[test]
    fn a_coordinate_that_overflows_in_mm_is_named() {
        // 1e306 m is 1e309 mm: past the largest f64
        assert_eq!(
            err("X [m],Y,Z,sigma\n1e306,1,0,0\n2,1,0,0\n3,1,0,0\n"),
            "s.csv:2:1: column \"X [m]\" is 1e306 on a point whose sigma (0) says it correlated (not finite in mm, with any displacement added)"
        );
        let drop = PointRules {
            outliers: OutlierPolicy::Drop,
            ..PointRules::default()
        };
        let c = parse_with(
            "X,Y,Z,sigma\n1,1,0,0\nNaN,1,0,0.5\n2,1,0,0\n3,1,0,0\n",
            &OPTS,
            drop,
        )
        .unwrap();
        assert_eq!((c.rows, c.outliers, c.uncorrelated), (4, 1, 0));
        assert_eq!(c.xy, vec![[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]);
    }
}

//! NRRD (`NRRD0004`), attached (`.nrrd`: header, blank line, data) or detached (`.nhdr`
//! naming its `.raw` / `.raw.gz` data file), one channel per file.
//!
//! Sizes are `NX NY NZ` (fastest first). Spacing and origin go in `space directions` and
//! `space origin` with `space: left-posterior-superior` and millimetre `space units`: VTK's
//! reader and 3D Slicer honour these, while plain `spacings` would put VTK's origin at 0.
//! The value mapping is a comment and `stereoct_*` key/value pairs.

use std::io::Write;

use flate2::Compression;
use flate2::write::GzEncoder;

use super::stage::{Staging, close, put};
use super::{Ctx, Encoding, ExportError, Order, Volume, channel_meaning, io_err, num};

/// gzip level of `--gzip`: see the note on vti's level.
const GZIP_LEVEL: u32 = 1;

/// One volume: a header with its data attached, or a header and a detached data file.
pub(crate) fn write(ctx: &Ctx, vol: &mut Volume, stage: &mut Staging) -> Result<(), ExportError> {
    let header_path = vol.file.clone();
    let data_name = vol
        .extra
        .as_ref()
        .and_then(|p| p.file_name())
        .map(|n| n.to_string_lossy().into_owned());
    let text = header_text(ctx, vol, data_name.as_deref());
    match vol.extra.clone() {
        Some(data_path) => {
            let w = stage.create(&data_path, false)?;
            let w = write_data(ctx, vol, w, &data_path)?;
            close(w, &data_path)?;
            stage.write_text(&header_path, &text)?;
        }
        None => {
            let mut w = stage.create(&header_path, true)?;
            put(&mut w, text.as_bytes(), &header_path)?;
            let w = write_data(ctx, vol, w, &header_path)?;
            close(w, &header_path)?;
        }
    }
    Ok(())
}

/// Streams the voxels (gzip-compressed with `--gzip`) and hands the writer back.
fn write_data<W: Write>(
    ctx: &Ctx,
    vol: &mut Volume,
    w: W,
    path: &std::path::Path,
) -> Result<W, ExportError> {
    if ctx.gzip {
        let mut z = GzEncoder::new(w, Compression::new(GZIP_LEVEL));
        ctx.stream(vol, Order::Little, path, |b| put(&mut z, b, path))?;
        z.finish().map_err(io_err(path))
    } else {
        let mut w = w;
        ctx.stream(vol, Order::Little, path, |b| put(&mut w, b, path))?;
        Ok(w)
    }
}

fn header_text(ctx: &Ctx, vol: &Volume, data_file: Option<&str>) -> String {
    let ty = match vol.enc.type_name() {
        "float32" => "float",
        other => other,
    };
    let [sx, sy, sz] = ctx.spacing_mm;
    let [ox, oy, oz] = ctx.origin_mm;
    let mut h = String::new();
    h.push_str("NRRD0004\n");
    h.push_str("# Complete NRRD file format specification at:\n");
    h.push_str("# http://teem.sourceforge.net/nrrd/format.html\n");
    h.push_str(&format!(
        "# stereoct {} ({}), layers {}..{}\n",
        vol.channel,
        channel_meaning(vol.channel),
        ctx.first,
        ctx.last
    ));
    h.push_str(&format!("# value mapping: {}\n", vol.enc.describe()));
    h.push_str(&format!("type: {ty}\n"));
    h.push_str("dimension: 3\n");
    h.push_str("space: left-posterior-superior\n");
    h.push_str(&format!("sizes: {} {} {}\n", ctx.nx, ctx.ny, ctx.nz));
    h.push_str(&format!(
        "space directions: ({},0,0) (0,{},0) (0,0,{})\n",
        num(sx),
        num(sy),
        num(sz)
    ));
    h.push_str("kinds: domain domain domain\n");
    h.push_str("endian: little\n");
    h.push_str(&format!(
        "encoding: {}\n",
        if ctx.gzip { "gzip" } else { "raw" }
    ));
    h.push_str(&format!(
        "space origin: ({},{},{})\n",
        num(ox),
        num(oy),
        num(oz)
    ));
    h.push_str("space units: \"mm\" \"mm\" \"mm\"\n");
    h.push_str(&format!("stereoct_channel:={}\n", vol.channel));
    h.push_str(&format!("stereoct_layers:={}..{}\n", ctx.first, ctx.last));
    h.push_str(&format!("stereoct_value_mapping:={}\n", vol.enc.describe()));
    match vol.enc {
        Encoding::Quant {
            lo_mm, hi_mm, max, ..
        } => {
            h.push_str("stereoct_value_unit:=mm\n");
            h.push_str(&format!(
                "stereoct_range_mm:={} {}\nstereoct_stored_range:=1 {max}\n",
                num(lo_mm),
                num(hi_mm)
            ));
            h.push_str("stereoct_no_data:=0\n");
        }
        Encoding::F32 => {
            h.push_str("stereoct_value_unit:=mm\n");
            h.push_str("stereoct_no_data:=NaN\n");
        }
        Encoding::Mask => h.push_str("stereoct_values:=0 powder, 255 part\n"),
    }
    match data_file {
        Some(name) => h.push_str(&format!("data file: {name}\n")),
        None => h.push('\n'),
    }
    h
}

#[cfg(test)]
mod tests {
    use std::io::Read;

    use super::super::tests::{HOLE, NX, NY, NZ, assert_thickness_f32, fixture, idx, k, le_u16};
    use super::super::{Dtype, Format};
    use stereoct_ingest::store::Channel;

    /// The header lines and the bytes after the blank line that ends the header.
    fn split(bytes: &[u8]) -> (Vec<String>, Vec<u8>) {
        let end = bytes
            .windows(2)
            .position(|w| w == b"\n\n")
            .map_or(bytes.len(), |p| p + 2);
        let text = std::str::from_utf8(&bytes[..end]).unwrap();
        (
            text.lines().map(str::to_string).collect(),
            bytes[end..].to_vec(),
        )
    }

    fn has(lines: &[String], line: &str) {
        assert!(lines.iter().any(|l| l == line), "no {line:?} in {lines:#?}");
    }

    #[test]
    fn attached_float_header_fields_and_voxels() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Nrrd, "t.nrrd", |_| {});
        let (lines, data) = split(&std::fs::read(out).unwrap());
        assert_eq!(lines[0], "NRRD0004");
        for l in [
            "type: float",
            "dimension: 3",
            "space: left-posterior-superior",
            "sizes: 4 3 2",
            "space directions: (0.24,0,0) (0,0.24,0) (0,0,0.06)",
            "kinds: domain domain domain",
            "endian: little",
            "encoding: raw",
            "space origin: (1.5,-2.25,0.12)",
            "space units: \"mm\" \"mm\" \"mm\"",
            "stereoct_channel:=thickness",
            "stereoct_layers:=3..4",
            "stereoct_value_unit:=mm",
            "stereoct_no_data:=NaN",
        ] {
            has(&lines, l);
        }
        assert!(!lines.iter().any(|l| l.starts_with("data file")));
        assert_thickness_f32(&data);
    }

    #[test]
    fn detached_u16_names_its_data_and_mapping() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Nrrd, "d.nhdr", |o| {
            o.dtype = Some(Dtype::U16);
            o.range_um = Some((0.0, 655.34));
        });
        let (lines, rest) = split(&std::fs::read(out).unwrap());
        assert!(rest.is_empty());
        for l in [
            "type: uint16",
            "sizes: 4 3 2",
            "endian: little",
            "encoding: raw",
            "stereoct_range_mm:=0 0.65534",
            "stereoct_stored_range:=1 65535",
            "stereoct_no_data:=0",
            "stereoct_value_unit:=mm",
        ] {
            has(&lines, l);
        }
        assert_eq!(lines.last().unwrap(), "data file: d.raw");
        let data = std::fs::read(fx.path("d.raw")).unwrap();
        assert_eq!(data.len(), NX * NY * NZ * 2);
        // Stored 1 + 100 k, little-endian; 0 for no data.
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = if (x, y, z) == HOLE {
                        0
                    } else {
                        1 + 100 * k(x, y, z)
                    };
                    assert_eq!(u32::from(le_u16(&data, 2 * idx(x, y, z))), want);
                }
            }
        }
    }

    #[test]
    fn gzip_and_the_mask() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Nrrd, "g.nrrd", |o| {
            o.gzip = true;
            o.channels = vec![Channel::Geometry];
        });
        let (lines, data) = split(&std::fs::read(out).unwrap());
        has(&lines, "type: uint8");
        has(&lines, "encoding: gzip");
        has(&lines, "stereoct_values:=0 powder, 255 part");
        let mut voxels = Vec::new();
        flate2::read::GzDecoder::new(&data[..])
            .read_to_end(&mut voxels)
            .unwrap();
        assert_eq!(voxels.len(), NX * NY * NZ);
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = if (x + y + z).is_multiple_of(2) {
                        255
                    } else {
                        0
                    };
                    assert_eq!(voxels[idx(x, y, z)], want);
                }
            }
        }
    }
}

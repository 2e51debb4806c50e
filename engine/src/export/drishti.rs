//! Drishti's preprocessed volume: `NAME.pvl.nc` (an XML text header, not NetCDF) and
//! `NAME.pvl.nc.001` (the voxels).
//!
//! The header is what Drishti's reader checks: line 1 `<!DOCTYPE Drishti_Header>`, line 2
//! exactly `<PvlDotNcFileHeader>` (no `<?xml?>` line), then `rawfile` (empty: there is no
//! raw file), `voxeltype` (the original type), `pvlvoxeltype`, `gridsize` "NZ NY NX" (slowest
//! first), `voxelunit`, `voxelsize` "vx vy vz" (x first), `description`, `slabsize` (NZ + 1:
//! one slab, so one `.001` file) and `rawmap` / `pvlmap`, matching lists of data values (mm)
//! and stored integers that keep the volume quantitative in Drishti's transfer functions.
//!
//! The data file starts with 13 bytes: the voxel type code (u8: 0 unsigned char, 2 unsigned
//! short), then NZ, NY, NX as little-endian i32; the voxels follow z-major with x fastest,
//! and the file is exactly `13 + NZ * NY * NX * bytes` long.

use super::stage::{Staging, close, put};
use super::{Ctx, Encoding, ExportError, Format, Order, Volume, channel_meaning, num, xml_escape};

/// Bytes before the voxels in the `.001` file.
pub(crate) const DATA_HEADER_BYTES: usize = 13;

/// One volume: the `.001` voxels and the `.pvl.nc` header naming them.
pub(crate) fn write(ctx: &Ctx, vol: &mut Volume, stage: &mut Staging) -> Result<(), ExportError> {
    let dim = |n: usize, what: &str, vol: &Volume| -> Result<i32, ExportError> {
        i32::try_from(n).map_err(|_| ExportError::TooLarge {
            path: vol.file.clone(),
            format: Format::Drishti,
            what: format!("{what} = {n} does not fit the header's 32-bit field"),
        })
    };
    let Some(data_path) = vol.extra.clone() else {
        return Ok(());
    };
    let code: u8 = match vol.enc {
        Encoding::Mask => 0,
        Encoding::Quant { max, .. } if max <= 255 => 0,
        Encoding::Quant { .. } => 2,
        Encoding::F32 => {
            return Err(ExportError::Usage {
                path: vol.file.clone(),
                message: "Drishti volumes are 8- or 16-bit".to_string(),
            });
        }
    };
    let mut head = Vec::with_capacity(DATA_HEADER_BYTES);
    head.push(code);
    head.extend_from_slice(&dim(ctx.nz, "NZ", vol)?.to_le_bytes());
    head.extend_from_slice(&dim(ctx.ny, "NY", vol)?.to_le_bytes());
    head.extend_from_slice(&dim(ctx.nx, "NX", vol)?.to_le_bytes());

    let mut w = stage.create(&data_path, false)?;
    put(&mut w, &head, &data_path)?;
    ctx.stream(vol, Order::Little, &data_path, |b| {
        put(&mut w, b, &data_path)
    })?;
    close(w, &data_path)?;

    stage.write_text(&vol.file, &header_text(ctx, vol))?;
    Ok(())
}

/// The `.pvl.nc` text.
fn header_text(ctx: &Ctx, vol: &Volume) -> String {
    let (voxeltype, pvlvoxeltype, rawmap, pvlmap) = match vol.enc {
        Encoding::Quant {
            lo_mm, hi_mm, max, ..
        } => (
            "float",
            if max > 255 {
                "unsigned short"
            } else {
                "unsigned char"
            },
            format!("{} {}", num(lo_mm), num(hi_mm)),
            format!("1 {max}"),
        ),
        Encoding::Mask | Encoding::F32 => (
            "unsigned char",
            "unsigned char",
            "0 255".to_string(),
            "0 255".to_string(),
        ),
    };
    let [sx, sy, sz] = ctx.spacing_mm;
    let [ox, oy, oz] = ctx.origin_mm;
    let description = format!(
        "stereoct {} ({}), layers {}..{} of {}. Voxels {} x {} x {} mm (x, y, z), origin ({}, \
         {}, {}) mm. Values: {}.",
        vol.channel,
        channel_meaning(vol.channel),
        ctx.first,
        ctx.last,
        ctx.store.path().display(),
        num(sx),
        num(sy),
        num(sz),
        num(ox),
        num(oy),
        num(oz),
        vol.enc.describe(),
    );
    format!(
        "<!DOCTYPE Drishti_Header>\n\
         <PvlDotNcFileHeader>\n\
         \x20 <rawfile></rawfile>\n\
         \x20 <voxeltype>{voxeltype}</voxeltype>\n\
         \x20 <pvlvoxeltype>{pvlvoxeltype}</pvlvoxeltype>\n\
         \x20 <gridsize>{nz} {ny} {nx}</gridsize>\n\
         \x20 <voxelunit>millimeter</voxelunit>\n\
         \x20 <voxelsize>{sx} {sy} {sz}</voxelsize>\n\
         \x20 <description>{description}</description>\n\
         \x20 <slabsize>{slab}</slabsize>\n\
         \x20 <rawmap>{rawmap}</rawmap>\n\
         \x20 <pvlmap>{pvlmap}</pvlmap>\n\
         </PvlDotNcFileHeader>\n",
        nz = ctx.nz,
        ny = ctx.ny,
        nx = ctx.nx,
        sx = num(sx),
        sy = num(sy),
        sz = num(sz),
        description = xml_escape(&description),
        slab = ctx.nz + 1,
    )
}

#[cfg(test)]
mod tests {
    use super::super::tests::{HOLE, NX, NY, NZ, fixture, idx, k, le_u16, value};
    use super::super::{Dtype, Format};
    use stereoct_ingest::store::Channel;

    fn i32_at(b: &[u8], at: usize) -> i32 {
        i32::from_le_bytes(b[at..at + 4].try_into().unwrap())
    }

    /// The exact line `  <name>...</name>` of a header.
    fn line<'a>(text: &'a str, name: &str) -> &'a str {
        let open = format!("  <{name}>");
        let l = text
            .lines()
            .find(|l| l.starts_with(&open))
            .unwrap_or_else(|| panic!("no <{name}> in\n{text}"));
        &l[open.len()..l.len() - name.len() - 3]
    }

    #[test]
    fn u8_header_and_data_file_byte_by_byte() {
        let fx = fixture();
        // 0..254 um: one stored step per um, so stored = 1 + k.
        let (_, out) = fx.export(Format::Drishti, "t.pvl.nc", |o| {
            o.range_um = Some((0.0, 254.0));
        });
        let text = std::fs::read_to_string(&out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[..2],
            ["<!DOCTYPE Drishti_Header>", "<PvlDotNcFileHeader>"]
        );
        assert_eq!(lines.last(), Some(&"</PvlDotNcFileHeader>"));
        assert_eq!(line(&text, "rawfile"), "");
        assert_eq!(line(&text, "voxeltype"), "float");
        assert_eq!(line(&text, "pvlvoxeltype"), "unsigned char");
        // Slowest first: NZ NY NX.
        assert_eq!(line(&text, "gridsize"), "2 3 4");
        assert_eq!(line(&text, "voxelunit"), "millimeter");
        // x first.
        assert_eq!(line(&text, "voxelsize"), "0.24 0.24 0.06");
        assert_eq!(line(&text, "slabsize"), "3", "NZ + 1: one slab");
        assert_eq!(line(&text, "rawmap"), "0 0.254");
        assert_eq!(line(&text, "pvlmap"), "1 255");
        let desc = line(&text, "description");
        assert!(desc.contains("layers 3..4"), "{desc}");
        assert!(desc.contains("origin (1.5, -2.25, 0.12) mm"), "{desc}");
        assert!(desc.contains("0.24 x 0.24 x 0.06 mm"), "{desc}");

        let data = std::fs::read(fx.path("t.pvl.nc.001")).unwrap();
        assert_eq!(data.len(), 13 + NX * NY * NZ);
        assert_eq!(data[0], 0, "unsigned char");
        assert_eq!(
            (i32_at(&data, 1), i32_at(&data, 5), i32_at(&data, 9)),
            (2, 3, 4)
        );
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = if (x, y, z) == HOLE { 0 } else { 1 + k(x, y, z) };
                    assert_eq!(u32::from(data[13 + idx(x, y, z)]), want, "({x},{y},{z})");
                }
            }
        }
    }

    #[test]
    fn u16_is_type_2_little_endian() {
        let fx = fixture();
        // 0..655.34 um in 65534 steps of 0.01 um: stored = 1 + 100 k.
        let (_, out) = fx.export(Format::Drishti, "w.pvl.nc", |o| {
            o.dtype = Some(Dtype::U16);
            o.range_um = Some((0.0, 655.34));
        });
        let text = std::fs::read_to_string(&out).unwrap();
        assert_eq!(line(&text, "pvlvoxeltype"), "unsigned short");
        assert_eq!(line(&text, "pvlmap"), "1 65535");
        assert_eq!(line(&text, "rawmap"), "0 0.65534");
        let data = std::fs::read(fx.path("w.pvl.nc.001")).unwrap();
        assert_eq!(data.len(), 13 + NX * NY * NZ * 2);
        assert_eq!(data[0], 2);
        assert_eq!(
            (i32_at(&data, 1), i32_at(&data, 5), i32_at(&data, 9)),
            (2, 3, 4)
        );
        // (3, 2, 1): k = 124, stored 12401 = 0x3071, low byte first.
        assert_eq!(data[13 + 2 * idx(3, 2, 1)..][..2], [0x71, 0x30]);
        for (x, y, z) in [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (3, 1, 1)] {
            assert_eq!(
                u32::from(le_u16(&data, 13 + 2 * idx(x, y, z))),
                1 + 100 * k(x, y, z),
                "({x},{y},{z})"
            );
        }
        assert_eq!(le_u16(&data, 13 + 2 * idx(HOLE.0, HOLE.1, HOLE.2)), 0);
    }

    #[test]
    fn the_mask_is_stored_as_is() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Drishti, "g.pvl.nc", |o| {
            o.channels = vec![Channel::Geometry];
        });
        let text = std::fs::read_to_string(&out).unwrap();
        assert_eq!(line(&text, "voxeltype"), "unsigned char");
        assert_eq!(line(&text, "rawmap"), "0 255");
        assert_eq!(line(&text, "pvlmap"), "0 255");
        let data = std::fs::read(fx.path("g.pvl.nc.001")).unwrap();
        assert_eq!(data.len(), 13 + NX * NY * NZ);
        assert_eq!(data[0], 0);
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = value(Channel::Geometry, x, y, z) as u8;
                    assert_eq!(data[13 + idx(x, y, z)], want, "({x},{y},{z})");
                }
            }
        }
    }
}

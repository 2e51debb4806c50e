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

//! Raw voxels (little-endian, x fastest, then y, then z) and a `PATH.json` sidecar that says
//! everything needed to read them: dims, dtype, byte order, order, spacing, origin, the
//! value mapping and the no-data value.

use serde_json::json;

use super::stage::{Staging, close, put};
use super::{Ctx, Encoding, ExportError, Order, Volume, channel_meaning, io_err};

/// The voxels of one volume and its sidecar.
pub(crate) fn write(ctx: &Ctx, vol: &mut Volume, stage: &mut Staging) -> Result<(), ExportError> {
    let Some(sidecar) = vol.extra.clone() else {
        return Ok(());
    };
    let path = vol.file.clone();
    let mut w = stage.create(&path, false)?;
    ctx.stream(vol, Order::Little, &path, |b| put(&mut w, b, &path))?;
    close(w, &path)?;

    let no_data = match vol.enc {
        Encoding::F32 => json!("NaN"),
        Encoding::Mask => json!(null),
        Encoding::Quant { .. } => json!(0),
    };
    let doc = json!({
        "format": "stereoct raw volume",
        "file": path.file_name().map(|n| n.to_string_lossy().into_owned()),
        "channel": vol.channel,
        "meaning": channel_meaning(vol.channel),
        "store": ctx.store.path().display().to_string(),
        "layers": [ctx.first, ctx.last],
        "dims": [ctx.nx, ctx.ny, ctx.nz],
        "shape_zyx": [ctx.nz, ctx.ny, ctx.nx],
        "dtype": vol.enc.type_name(),
        "byte_order": "little",
        "order": "x fastest, then y, then z (C order z,y,x)",
        "bytes": (ctx.layer_bytes(vol) * ctx.nz) as u64,
        "spacing_mm": ctx.spacing_mm,
        "origin_mm": ctx.origin_mm,
        "unit": if matches!(vol.enc, Encoding::Mask) { "mask" } else { "mm" },
        "value_mapping": vol.enc.mapping(),
        "value_mapping_text": vol.enc.describe(),
        "no_data": no_data,
    });
    let mut text = serde_json::to_string_pretty(&doc)
        .map_err(|e| io_err(&sidecar)(std::io::Error::other(e)))?;
    text.push('\n');
    stage.write_text(&sidecar, &text)?;
    Ok(())
}

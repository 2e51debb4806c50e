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

#[cfg(test)]
mod tests {
    use serde_json::{Value, json};

    use super::super::tests::{HOLE, NX, NY, NZ, assert_thickness_f32, fixture, idx, k};
    use super::super::{Dtype, Format};
    use stereoct_ingest::store::Channel;

    fn sidecar(path: &std::path::Path) -> Value {
        serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
    }

    #[test]
    fn float_voxels_and_their_sidecar() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Raw, "t.raw", |_| {});
        assert_thickness_f32(&std::fs::read(&out).unwrap());
        let s = sidecar(&fx.path("t.raw.json"));
        assert_eq!(s["file"], "t.raw");
        assert_eq!(s["channel"], "thickness");
        assert_eq!(s["layers"], json!([3, 4]));
        assert_eq!(s["dims"], json!([4, 3, 2]));
        assert_eq!(s["shape_zyx"], json!([2, 3, 4]));
        assert_eq!(s["dtype"], "float32");
        assert_eq!(s["byte_order"], "little");
        assert_eq!(s["bytes"], json!(NX * NY * NZ * 4));
        assert_eq!(s["spacing_mm"], json!([0.24, 0.24, 0.06]));
        let origin: Vec<f64> = serde_json::from_value(s["origin_mm"].clone()).unwrap();
        assert_eq!(origin[..2], [1.5, -2.25]);
        assert!((origin[2] - 0.12).abs() < 1e-12, "{origin:?}");
        assert_eq!(s["unit"], "mm");
        assert_eq!(s["no_data"], "NaN");
        assert_eq!(s["value_mapping"]["kind"], "identity");
    }

    #[test]
    fn u8_and_mask_sidecars() {
        let fx = fixture();
        fx.export(Format::Raw, "q.raw", |o| {
            o.dtype = Some(Dtype::U8);
            o.range_um = Some((0.0, 254.0));
            o.channels = vec![Channel::Thickness, Channel::Geometry];
        });
        let data = std::fs::read(fx.path("q-thickness.raw")).unwrap();
        assert_eq!(data.len(), NX * NY * NZ);
        for (x, y, z) in [(0, 0, 0), (3, 0, 0), (0, 2, 0), (1, 1, 1), (3, 2, 1)] {
            assert_eq!(u32::from(data[idx(x, y, z)]), 1 + k(x, y, z));
        }
        assert_eq!(data[idx(HOLE.0, HOLE.1, HOLE.2)], 0);
        let s = sidecar(&fx.path("q-thickness.raw.json"));
        assert_eq!(s["dtype"], "uint8");
        assert_eq!(s["bytes"], json!(NX * NY * NZ));
        assert_eq!(s["no_data"], 0);
        let m = &s["value_mapping"];
        assert_eq!(m["kind"], "linear");
        assert_eq!(m["lo_mm"], 0.0);
        assert_eq!(m["hi_mm"], 0.254);
        assert_eq!(
            (m["stored_min"].clone(), m["stored_max"].clone()),
            (json!(1), json!(255))
        );
        assert_eq!(m["no_data"], 0);
        assert!((m["step_mm"].as_f64().unwrap() - 0.001).abs() < 1e-15);
        let g = sidecar(&fx.path("q-geometry.raw.json"));
        assert_eq!(g["unit"], "mask");
        assert_eq!(g["no_data"], Value::Null);
        assert_eq!(g["value_mapping"]["kind"], "mask");
        assert_eq!(g["file"], "q-geometry.raw");
    }
}

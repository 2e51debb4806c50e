//! VTK XML ImageData (`.vti`), read by ParaView, VTK and pyvista.
//!
//! One file holds every channel as a named point-data array (float32 millimetres with NaN
//! for no data; the geometry as UInt8). `WholeExtent` is `0 NX-1 0 NY-1 0 NZ-1`, `Spacing`
//! and `Origin` are in millimetres. The arrays are appended raw binary after the `_` of
//! `<AppendedData>`, in order, each prefixed by its byte count (`header_type="UInt64"`), and
//! each `offset` counts bytes from just after the `_`.
//!
//! With compression (`vtkZLibDataCompressor`) each array is split into blocks of one layer,
//! each block a zlib stream, behind the compressor's header of UInt64s: the number of
//! blocks, the uncompressed block size, the size of a partial last block (0: none) and the
//! compressed size of every block. Compressed sizes are known only after compressing, so
//! the block header and the `offset` attributes (written space-padded to a fixed width) are
//! patched in place once the data is written.

use std::io::{Seek, SeekFrom, Write};

use flate2::Compression;
use flate2::write::ZlibEncoder;
use stereoct_ingest::store::Channel;

use super::stage::{Staging, close, put};
use super::{Ctx, Encoding, ExportError, Order, Volume, channel_meaning, io_err, num, xml_escape};

/// zlib level of `--gzip`: level 1 keeps most of the gain on these data at a fraction of the
/// time of the default 6.
const ZLIB_LEVEL: u32 = 1;

/// Width of an `offset` value that is patched later (u64 has at most 20 digits).
const OFFSET_WIDTH: usize = 20;

pub(crate) fn write(
    ctx: &Ctx,
    vols: &mut [Volume],
    stage: &mut Staging,
) -> Result<(), ExportError> {
    let Some(path) = vols.first().map(|v| v.file.clone()) else {
        return Ok(());
    };
    let nz = ctx.nz;
    let sizes: Vec<u64> = vols
        .iter()
        .map(|v| (ctx.layer_bytes(v) * nz) as u64)
        .collect();
    let extent = format!("0 {} 0 {} 0 {}", ctx.nx - 1, ctx.ny - 1, nz - 1);
    let [sx, sy, sz] = ctx.spacing_mm;
    let [ox, oy, oz] = ctx.origin_mm;
    let scalars = vols
        .iter()
        .find(|v| v.channel != Channel::Geometry)
        .or(vols.first())
        .map(|v| v.channel.name())
        .unwrap_or("");

    let mut xml = String::new();
    xml.push_str("<?xml version=\"1.0\"?>\n");
    xml.push_str(
        "<VTKFile type=\"ImageData\" version=\"1.0\" byte_order=\"LittleEndian\" \
         header_type=\"UInt64\"",
    );
    if ctx.gzip {
        xml.push_str(" compressor=\"vtkZLibDataCompressor\"");
    }
    xml.push_str(">\n");
    xml.push_str(&format!(
        "  <!-- stereoct export of {}, layers {}..{}; coordinates in mm, z = (layer - 1) * {} mm.\n",
        xml_escape(&ctx.store.path().display().to_string()).replace("--", "- -"),
        ctx.first,
        ctx.last,
        num(sz)
    ));
    for v in vols.iter() {
        xml.push_str(&format!(
            "       {}: {}; {}.\n",
            v.channel,
            channel_meaning(v.channel),
            v.enc.describe()
        ));
    }
    xml.push_str("  -->\n");
    xml.push_str(&format!(
        "  <ImageData WholeExtent=\"{extent}\" Origin=\"{} {} {}\" Spacing=\"{} {} {}\" \
         Direction=\"1 0 0 0 1 0 0 0 1\">\n",
        num(ox),
        num(oy),
        num(oz),
        num(sx),
        num(sy),
        num(sz)
    ));
    xml.push_str(&format!("    <Piece Extent=\"{extent}\">\n"));
    xml.push_str(&format!("      <PointData Scalars=\"{scalars}\">\n"));
    // Where each `offset` value sits in the header, for patching.
    let mut offset_at: Vec<usize> = Vec::with_capacity(vols.len());
    let mut next_offset = 0u64;
    for (v, &size) in vols.iter().zip(&sizes) {
        let ty = match v.enc {
            Encoding::F32 => "Float32",
            Encoding::Quant { max, .. } if max > 255 => "UInt16",
            Encoding::Quant { .. } | Encoding::Mask => "UInt8",
        };
        xml.push_str(&format!(
            "        <DataArray type=\"{ty}\" Name=\"{}\" NumberOfComponents=\"1\" \
             format=\"appended\" offset=\"",
            v.channel
        ));
        offset_at.push(xml.len());
        if ctx.gzip {
            xml.push_str(&" ".repeat(OFFSET_WIDTH));
        } else {
            xml.push_str(&next_offset.to_string());
            next_offset += 8 + size;
        }
        xml.push_str("\"/>\n");
    }
    xml.push_str("      </PointData>\n");
    xml.push_str("      <CellData>\n      </CellData>\n");
    xml.push_str("    </Piece>\n  </ImageData>\n");
    xml.push_str("  <AppendedData encoding=\"raw\">\n   _");

    let mut w = stage.create(&path, true)?;
    put(&mut w, xml.as_bytes(), &path)?;
    let base = xml.len() as u64;
    let mut pos = 0u64;
    let mut starts = Vec::with_capacity(vols.len());
    let mut zbuf = Vec::new();
    for (v, &size) in vols.iter_mut().zip(&sizes) {
        starts.push(pos);
        if !ctx.gzip {
            put(&mut w, &size.to_le_bytes(), &path)?;
            pos += 8;
            ctx.stream(v, Order::Little, &path, |b| {
                pos += b.len() as u64;
                put(&mut w, b, &path)
            })?;
            continue;
        }
        let head_at = base + pos;
        let head_len = (3 + nz) * 8;
        put(&mut w, &vec![0u8; head_len], &path)?;
        pos += head_len as u64;
        let mut block_sizes = Vec::with_capacity(nz);
        ctx.stream(v, Order::Little, &path, |b| {
            zbuf.clear();
            let mut z = ZlibEncoder::new(&mut zbuf, Compression::new(ZLIB_LEVEL));
            z.write_all(b).map_err(io_err(&path))?;
            z.finish().map_err(io_err(&path))?;
            put(&mut w, &zbuf, &path)?;
            pos += zbuf.len() as u64;
            block_sizes.push(zbuf.len() as u64);
            Ok(())
        })?;
        let mut head = Vec::with_capacity(head_len);
        for x in [nz as u64, ctx.layer_bytes(v) as u64, 0]
            .into_iter()
            .chain(block_sizes)
        {
            head.extend_from_slice(&x.to_le_bytes());
        }
        patch(&mut w, head_at, &head, &path)?;
    }
    put(&mut w, b"\n  </AppendedData>\n</VTKFile>\n", &path)?;
    if ctx.gzip {
        for (&at, &start) in offset_at.iter().zip(&starts) {
            let text = format!("{start:<OFFSET_WIDTH$}");
            patch(&mut w, at as u64, text.as_bytes(), &path)?;
        }
    }
    close(w, &path)
}

/// Overwrites `bytes` at `at`, then returns to the end of the file.
fn patch(
    w: &mut (impl Write + Seek),
    at: u64,
    bytes: &[u8],
    path: &std::path::Path,
) -> Result<(), ExportError> {
    w.seek(SeekFrom::Start(at)).map_err(io_err(path))?;
    w.write_all(bytes).map_err(io_err(path))?;
    w.seek(SeekFrom::End(0)).map_err(io_err(path))?;
    Ok(())
}

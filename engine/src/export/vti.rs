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

#[cfg(test)]
mod tests {
    use std::io::Read;

    use super::super::Format;
    use super::super::tests::{NX, NY, NZ, assert_thickness_f32, fixture, idx, value};
    use stereoct_ingest::store::Channel;

    fn u64_at(b: &[u8], at: usize) -> u64 {
        u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
    }

    fn attr<'a>(element: &'a str, name: &str) -> &'a str {
        let key = format!(" {name}=\"");
        let start = element.find(&key).unwrap_or_else(|| panic!("no {name}")) + key.len();
        &element[start..start + element[start..].find('"').unwrap()]
    }

    /// The XML before the appended data, the bytes after its `_`, and the DataArray tags.
    fn split(bytes: &[u8]) -> (String, Vec<u8>, Vec<String>) {
        let marker = b"<AppendedData encoding=\"raw\">\n   _";
        let at = bytes
            .windows(marker.len())
            .position(|w| w == marker)
            .unwrap()
            + marker.len();
        let xml = String::from_utf8(bytes[..at].to_vec()).unwrap();
        let arrays = xml
            .split("<DataArray")
            .skip(1)
            .map(|e| e[..e.find("/>").unwrap()].to_string())
            .collect();
        let tail = b"\n  </AppendedData>\n</VTKFile>\n";
        assert!(bytes.ends_with(tail));
        (xml, bytes[at..bytes.len() - tail.len()].to_vec(), arrays)
    }

    #[test]
    fn appended_arrays_with_their_byte_counts() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Vti, "v.vti", |o| {
            o.channels = vec![Channel::Thickness, Channel::Geometry, Channel::Fused];
        });
        let (xml, data, arrays) = split(&std::fs::read(out).unwrap());
        let file = &xml[xml.find("<VTKFile").unwrap()..];
        assert_eq!(attr(file, "byte_order"), "LittleEndian");
        assert_eq!(attr(file, "header_type"), "UInt64");
        assert!(!xml.contains("compressor"));
        let image = &xml[xml.find("<ImageData").unwrap()..];
        assert_eq!(attr(image, "WholeExtent"), "0 3 0 2 0 1");
        assert_eq!(attr(image, "Origin"), "1.5 -2.25 0.12");
        assert_eq!(attr(image, "Spacing"), "0.24 0.24 0.06");
        let piece = &xml[xml.find("<Piece").unwrap()..];
        assert_eq!(attr(piece, "Extent"), "0 3 0 2 0 1");
        let point = &xml[xml.find("<PointData").unwrap()..];
        assert_eq!(attr(point, "Scalars"), "thickness");

        let n = NX * NY * NZ;
        let want = [
            ("thickness", "Float32", 0),
            ("geometry", "UInt8", 8 + 4 * n),
            ("fused", "Float32", 8 + 4 * n + 8 + n),
        ];
        assert_eq!(arrays.len(), 3);
        for (a, (name, ty, offset)) in arrays.iter().zip(want) {
            assert_eq!(attr(a, "Name"), name);
            assert_eq!(attr(a, "type"), ty);
            assert_eq!(attr(a, "format"), "appended");
            assert_eq!(attr(a, "NumberOfComponents"), "1");
            assert_eq!(attr(a, "offset"), offset.to_string());
        }
        assert_eq!(data.len(), 8 + 4 * n + 8 + n + 8 + 4 * n);
        assert_eq!(u64_at(&data, 0), (4 * n) as u64);
        assert_thickness_f32(&data[8..8 + 4 * n]);
        let g = 8 + 4 * n;
        assert_eq!(u64_at(&data, g), n as u64);
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = value(Channel::Geometry, x, y, z) as u8;
                    assert_eq!(data[g + 8 + idx(x, y, z)], want);
                }
            }
        }
        let f = g + 8 + n;
        assert_eq!(u64_at(&data, f), (4 * n) as u64);
        let at = f + 8 + 4 * idx(3, 1, 1);
        let got = f32::from_le_bytes(data[at..at + 4].try_into().unwrap());
        assert_eq!(got, value(Channel::Fused, 3, 1, 1));
    }

    #[test]
    fn zlib_blocks_one_a_layer_and_patched_offsets() {
        let fx = fixture();
        let (_, out) = fx.export(Format::Vti, "z.vti", |o| {
            o.channels = vec![Channel::Thickness, Channel::Geometry];
            o.gzip = true;
        });
        let (xml, data, arrays) = split(&std::fs::read(out).unwrap());
        let file = &xml[xml.find("<VTKFile").unwrap()..];
        assert_eq!(attr(file, "compressor"), "vtkZLibDataCompressor");
        let offsets: Vec<usize> = arrays
            .iter()
            .map(|a| attr(a, "offset").trim().parse().unwrap())
            .collect();
        assert_eq!(offsets[0], 0);
        let mut at = 0;
        let mut bodies = Vec::new();
        for (a, bytes) in [(0, 4), (1, 1)] {
            assert_eq!(offsets[a], at, "array {a} starts where the last ended");
            assert_eq!(u64_at(&data, at), NZ as u64, "blocks");
            assert_eq!(
                u64_at(&data, at + 8),
                (NX * NY * bytes) as u64,
                "block size"
            );
            assert_eq!(u64_at(&data, at + 16), 0, "no partial block");
            let sizes: Vec<usize> = (0..NZ)
                .map(|b| u64_at(&data, at + 24 + 8 * b) as usize)
                .collect();
            let mut p = at + 24 + 8 * NZ;
            let mut body = Vec::new();
            for s in sizes {
                let mut layer = Vec::new();
                flate2::read::ZlibDecoder::new(&data[p..p + s])
                    .read_to_end(&mut layer)
                    .unwrap();
                assert_eq!(layer.len(), NX * NY * bytes);
                body.extend(layer);
                p += s;
            }
            bodies.push(body);
            at = p;
        }
        assert_eq!(at, data.len());
        assert_thickness_f32(&bodies[0]);
        for z in 0..NZ {
            for y in 0..NY {
                for x in 0..NX {
                    let want = value(Channel::Geometry, x, y, z) as u8;
                    assert_eq!(bodies[1][idx(x, y, z)], want);
                }
            }
        }
    }
}

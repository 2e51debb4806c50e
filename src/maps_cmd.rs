//! `stereoct maps`: 2-D maps of one layer as PNG figures (figures 3.6, 3.9, 3.10).

use std::path::PathBuf;

use serde_json::json;
use stereoct_engine::figures::colormap::Colormap;
use stereoct_engine::figures::maps::{self, MapOptions};
use stereoct_ingest::Manifest;
use stereoct_ingest::store::Channel;

use crate::{CmdResult, Failure};

/// The channels drawn when none is named.
const DEFAULT_CHANNELS: [Channel; 4] = [
    Channel::Unfused,
    Channel::Fused,
    Channel::Thickness,
    Channel::Densification,
];

fn parse_range(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("expected LO,HI in um, got \"{s}\""))?;
    match v.as_slice() {
        [a, b] if a.is_finite() && b.is_finite() && a < b => Ok([*a, *b]),
        [_, _] => Err(format!("LO must be below HI in \"{s}\"")),
        _ => Err(format!("expected LO,HI in um, got \"{s}\"")),
    }
}

#[derive(clap::Args, Debug)]
pub struct MapsArgs {
    /// The store (written by `stereoct ingest`)
    store: PathBuf,
    /// The layer to draw
    #[arg(long)]
    layer: u32,
    /// Channel(s) to draw: unfused, fused, thickness, densification, fused_thickness, height
    /// (repeat the flag or separate by commas) [default: unfused, fused, thickness, densification]
    #[arg(long, value_delimiter = ',')]
    channel: Vec<String>,
    /// Output directory: files DIR/layer-NNNN-<channel>.png
    #[arg(long)]
    out: PathBuf,
    /// Values at the ends of the colormap, LO,HI in um (for every channel drawn)
    #[arg(long, value_parser = parse_range, allow_hyphen_values = true)]
    range_um: Option<[f64; 2]>,
    /// coolwarm, viridis, grayscale, jet (for every channel drawn)
    #[arg(long)]
    colormap: Option<String>,
    /// Figure width in pixels
    #[arg(long, default_value_t = 1200, value_parser = clap::value_parser!(u32).range(320..=8192))]
    width: u32,
    /// Leave the data summary out of the subtitle
    #[arg(long)]
    no_stats: bool,
    /// Print what was written as JSON
    #[arg(long)]
    json: bool,
}

fn usage(msg: impl Into<String>) -> Failure {
    Failure::Usage(msg.into())
}

fn parse_channels(names: &[String]) -> Result<Vec<Channel>, Failure> {
    if names.is_empty() {
        return Ok(DEFAULT_CHANNELS.to_vec());
    }
    let mut out = Vec::new();
    for n in names {
        let n = n.trim();
        match Channel::parse(n) {
            Some(c) if c != Channel::Geometry => {
                if !out.contains(&c) {
                    out.push(c);
                }
            }
            Some(_) => {
                return Err(usage(
                    "channel \"geometry\" is a mask, not a height map; channels: unfused, fused, thickness, densification, fused_thickness, height",
                ));
            }
            None => {
                return Err(usage(format!(
                    "unknown channel \"{n}\"; channels: unfused, fused, thickness, densification, fused_thickness, height"
                )));
            }
        }
    }
    Ok(out)
}

/// The layer numbers of a store as "1..20" (or a list when there are gaps).
fn describe_layers(layers: &[u32]) -> String {
    match (layers.first(), layers.last()) {
        (Some(a), Some(b)) if (b - a) as usize + 1 == layers.len() => format!("{a}..{b}"),
        (Some(_), Some(_)) if layers.len() <= 12 => layers
            .iter()
            .map(u32::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        (Some(a), Some(b)) => format!("{} layers in {a}..{b}", layers.len()),
        _ => "none".into(),
    }
}

pub fn run_maps(a: &MapsArgs) -> CmdResult {
    let channels = parse_channels(&a.channel)?;
    let colormap = match &a.colormap {
        Some(c) => Some(Colormap::parse(c).ok_or_else(|| {
            usage(format!(
                "unknown colormap \"{c}\"; colormaps: coolwarm, viridis, grayscale, jet"
            ))
        })?),
        None => None,
    };
    let store = crate::open_store(&a.store)?;
    if !store.layers().contains(&a.layer) {
        return Err(usage(format!(
            "layer {} is not in {} (it has {})",
            a.layer,
            a.store.display(),
            describe_layers(store.layers())
        )));
    }
    let manifest: Option<Manifest> = serde_json::from_value(store.header().manifest.clone()).ok();
    let grid = store.header().grid;

    let mut written = Vec::new();
    for &channel in &channels {
        let map = store.read_map(channel, a.layer)?;
        let mut opts = MapOptions::for_channel(channel, a.layer, manifest.as_ref());
        if let Some(r) = a.range_um {
            opts.range_um = Some(r);
        }
        if let Some(c) = colormap {
            opts.colormap = c;
        }
        opts.width = a.width;
        opts.stats = !a.no_stats;
        let img = maps::render_map(&map, &grid, &opts);
        let path = a
            .out
            .join(format!("layer-{:04}-{}.png", a.layer, channel.name()));
        img.save_png(&path)?;
        written.push((channel, path, img.range_um, opts.colormap));
    }

    if a.json {
        let files: Vec<_> = written
            .iter()
            .map(|(c, p, r, m)| {
                json!({
                    "channel": c.name(),
                    "file": p.display().to_string(),
                    "range_um": r,
                    "colormap": m.name(),
                })
            })
            .collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({"layer": a.layer, "files": files}))?
        );
    } else {
        for (c, p, r, m) in &written {
            println!(
                "{} -> {} ({} to {} um, {})",
                c.name(),
                p.display(),
                r[0],
                r[1],
                m.name()
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_and_channels_parse() {
        assert_eq!(parse_range("-150,150").unwrap(), [-150.0, 150.0]);
        assert!(parse_range("5,1").is_err());
        assert!(parse_range("5").is_err());
        assert!(parse_channels(&["bogus".into()]).is_err());
        assert!(parse_channels(&["geometry".into()]).is_err());
        assert_eq!(parse_channels(&[]).ok(), Some(DEFAULT_CHANNELS.to_vec()));
        assert_eq!(
            parse_channels(&["height".into(), "height".into()]).ok(),
            Some(vec![Channel::Height])
        );
        assert_eq!(describe_layers(&[1, 2, 3]), "1..3");
        assert_eq!(describe_layers(&[1, 3]), "1, 3");
    }
}

//! Changes to a render spec from outside: `stereoct render` flags, a viewer URL's query
//! string (`stereoct serve`'s `/api/render.png`, `stereoct render --from-url`). One set of
//! keys, one parser per value, one place that applies them over a preset or a spec file.

use crate::figures::colormap::Colormap;
use crate::render::scene::{CameraSpec, Projection};
use crate::render::tf::Mode;
use crate::render::{Backend, ClipPlane, Preset, RenderError, RenderSpec, camera_of};

/// Overrides of a render spec; `None` keeps the base's value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub preset: Option<Preset>,
    pub channel: Option<String>,
    pub size: Option<[u32; 2]>,
    pub view: Option<String>,
    pub azimuth_deg: Option<f64>,
    pub elevation_deg: Option<f64>,
    pub zoom: Option<f64>,
    /// The world point (mm) the view centres on and orbits around.
    pub target_mm: Option<[f64; 3]>,
    pub projection: Option<Projection>,
    pub layers: Option<[u32; 2]>,
    /// Half width of the hidden band around its centre (um); 0 shows everything.
    pub threshold_um: Option<f64>,
    pub range_um: Option<[f64; 2]>,
    pub colormap: Option<Colormap>,
    pub geometry: Option<bool>,
    pub backend: Option<Backend>,
    pub mode: Option<Mode>,
    pub z_exaggeration: Option<f64>,
    pub crop_mm: Option<[f64; 4]>,
    pub clip_plane: Option<ClipPlane>,
    pub title: Option<String>,
    pub annotate: Option<bool>,
}

/// The keys of a render query, in the order the viewer writes them.
pub const QUERY_KEYS: [&str; 19] = [
    "preset",
    "channel",
    "size",
    "view",
    "azimuth",
    "elevation",
    "zoom",
    "target_mm",
    "projection",
    "layers",
    "threshold_um",
    "range_um",
    "colormap",
    "geometry",
    "mode",
    "z_exaggeration",
    "crop_mm",
    "clip",
    "annotate",
];

/// Keys of the viewer's page URL that are its own state, not the render's (the layer of the
/// map panel): `--from-url` passes over them.
pub const PAGE_KEYS: [&str; 2] = ["layer", "map"];

fn usage(msg: String) -> RenderError {
    RenderError::Usage(msg)
}

/// `WxH`, e.g. `1024x768`.
pub fn parse_size(s: &str) -> Result<[u32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH, got \"{s}\""))?;
    let n = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("expected WxH, got \"{s}\""))
    };
    Ok([n(w)?, n(h)?])
}

fn numbers(s: &str) -> Option<Vec<f64>> {
    s.split(',')
        .map(|t| t.trim().parse::<f64>().ok().filter(|v| v.is_finite()))
        .collect()
}

/// `LO,HI` with LO < HI.
pub fn parse_pair(s: &str) -> Result<[f64; 2], String> {
    match numbers(s).as_deref() {
        Some([a, b]) if a < b => Ok([*a, *b]),
        Some([_, _]) => Err(format!("LO must be below HI in \"{s}\"")),
        _ => Err(format!("expected LO,HI, got \"{s}\"")),
    }
}

/// `X0,X1,Y0,Y1` in mm with X0 < X1 and Y0 < Y1.
pub fn parse_box(s: &str) -> Result<[f64; 4], String> {
    match numbers(s).as_deref() {
        Some([a, b, c, d]) if a < b && c < d => Ok([*a, *b, *c, *d]),
        _ => Err(format!(
            "expected X0,X1,Y0,Y1 in mm with X0 < X1 and Y0 < Y1, got \"{s}\""
        )),
    }
}

/// `X,Y,Z` in mm.
pub fn parse_point(s: &str) -> Result<[f64; 3], String> {
    match numbers(s).as_deref() {
        Some([x, y, z]) => Ok([*x, *y, *z]),
        _ => Err(format!("expected X,Y,Z in mm, got \"{s}\"")),
    }
}

/// `NX,NY,NZ,OFFSET_MM`: points with dot(normal, p) > offset are cut away.
pub fn parse_clip(s: &str) -> Result<ClipPlane, String> {
    match numbers(s).as_deref() {
        Some([x, y, z, o]) => Ok(ClipPlane {
            normal: [*x, *y, *z],
            offset_mm: *o,
        }),
        _ => Err(format!("expected NX,NY,NZ,OFFSET_MM, got \"{s}\"")),
    }
}

/// An inclusive layer range `A..B` (or one layer `A`).
pub fn parse_layers(s: &str) -> Result<[u32; 2], String> {
    let num = |t: &str| {
        t.trim()
            .parse::<u32>()
            .map_err(|_| format!("expected a layer range A..B, got \"{s}\""))
    };
    let r = match s.split_once("..") {
        Some((a, b)) => [num(a)?, num(b.trim_start_matches('='))?],
        None => [num(s)?; 2],
    };
    if r[0] > r[1] {
        return Err(format!(
            "empty layer range \"{s}\": {} is after {}",
            r[0], r[1]
        ));
    }
    Ok(r)
}

pub fn parse_preset(s: &str) -> Result<Preset, String> {
    Preset::parse(s).ok_or_else(|| {
        format!("unknown preset \"{s}\"; presets: raw, enhanced, geometry, overlay, thickness")
    })
}

pub fn parse_colormap(s: &str) -> Result<Colormap, String> {
    Colormap::parse(s).ok_or_else(|| {
        format!("unknown colormap \"{s}\"; colormaps: coolwarm, viridis, grayscale, jet")
    })
}

fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" | "true" | "1" => Ok(true),
        "off" | "false" | "0" => Ok(false),
        _ => Err(format!("expected on or off, got \"{s}\"")),
    }
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    match s {
        "composite" => Ok(Mode::Composite),
        "mip" => Ok(Mode::Mip),
        "minip" => Ok(Mode::Minip),
        _ => Err(format!(
            "unknown mode \"{s}\"; modes: composite, mip, minip"
        )),
    }
}

fn parse_projection(s: &str) -> Result<Projection, String> {
    match s {
        "orthographic" => Ok(Projection::Orthographic),
        "perspective" => Ok(Projection::Perspective),
        _ => Err(format!(
            "unknown projection \"{s}\"; projections: orthographic, perspective"
        )),
    }
}

fn parse_number(s: &str) -> Result<f64, String> {
    s.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| format!("expected a number, got \"{s}\""))
}

impl Overrides {
    /// Parses a query string (`a=1&b=2`, percent-encoded, no leading `?`). Every key must be
    /// one of [`QUERY_KEYS`] or of `ignore` (passed over), and appear once.
    pub fn from_query(query: &str, ignore: &[&str]) -> Result<Overrides, RenderError> {
        let mut o = Overrides::default();
        let mut seen: Vec<String> = Vec::new();
        for (key, value) in form_urlencoded::parse(query.as_bytes()) {
            if seen.iter().any(|k| *k == key) {
                return Err(usage(format!("key \"{key}\" is given twice")));
            }
            seen.push(key.to_string());
            if ignore.contains(&key.as_ref()) {
                continue;
            }
            o.set(&key, &value)
                .map_err(|m| usage(format!("{key}: {m}")))?;
        }
        Ok(o)
    }

    /// The render query of a viewer URL (`http://host:port/?azimuth=...`, or an
    /// `/api/render.png?...` address); the page's own keys are passed over.
    pub fn from_url(url: &str) -> Result<Overrides, RenderError> {
        let no_fragment = url.split('#').next().unwrap_or("");
        let query = no_fragment.split_once('?').map_or("", |(_, q)| q);
        Overrides::from_query(query, &PAGE_KEYS)
    }

    fn set(&mut self, key: &str, v: &str) -> Result<(), String> {
        match key {
            "preset" => self.preset = Some(parse_preset(v)?),
            "channel" => self.channel = Some(v.to_string()),
            "size" => self.size = Some(parse_size(v)?),
            "view" => self.view = Some(v.to_string()),
            "azimuth" => self.azimuth_deg = Some(parse_number(v)?),
            "elevation" => self.elevation_deg = Some(parse_number(v)?),
            "zoom" => self.zoom = Some(parse_number(v)?),
            "target_mm" => self.target_mm = Some(parse_point(v)?),
            "projection" => self.projection = Some(parse_projection(v)?),
            "layers" => self.layers = Some(parse_layers(v)?),
            "threshold_um" => self.threshold_um = Some(parse_number(v)?),
            "range_um" => self.range_um = Some(parse_pair(v)?),
            "colormap" => self.colormap = Some(parse_colormap(v)?),
            "geometry" => self.geometry = Some(parse_on_off(v)?),
            "mode" => self.mode = Some(parse_mode(v)?),
            "z_exaggeration" => self.z_exaggeration = Some(parse_number(v)?),
            "crop_mm" => self.crop_mm = Some(parse_box(v)?),
            "clip" => self.clip_plane = Some(parse_clip(v)?),
            "annotate" => self.annotate = Some(parse_on_off(v)?),
            other => {
                return Err(format!(
                    "unknown key \"{other}\"; keys: {}",
                    QUERY_KEYS.join(", ")
                ));
            }
        }
        Ok(())
    }

    /// `self` where it says something, else `under` (flags over a URL's view).
    pub fn over(self, under: Overrides) -> Overrides {
        let Overrides {
            preset,
            channel,
            size,
            view,
            azimuth_deg,
            elevation_deg,
            zoom,
            target_mm,
            projection,
            layers,
            threshold_um,
            range_um,
            colormap,
            geometry,
            backend,
            mode,
            z_exaggeration,
            crop_mm,
            clip_plane,
            title,
            annotate,
        } = self;
        Overrides {
            preset: preset.or(under.preset),
            channel: channel.or(under.channel),
            size: size.or(under.size),
            view: view.or(under.view),
            azimuth_deg: azimuth_deg.or(under.azimuth_deg),
            elevation_deg: elevation_deg.or(under.elevation_deg),
            zoom: zoom.or(under.zoom),
            target_mm: target_mm.or(under.target_mm),
            projection: projection.or(under.projection),
            layers: layers.or(under.layers),
            threshold_um: threshold_um.or(under.threshold_um),
            range_um: range_um.or(under.range_um),
            colormap: colormap.or(under.colormap),
            geometry: geometry.or(under.geometry),
            backend: backend.or(under.backend),
            mode: mode.or(under.mode),
            z_exaggeration: z_exaggeration.or(under.z_exaggeration),
            crop_mm: crop_mm.or(under.crop_mm),
            clip_plane: clip_plane.or(under.clip_plane),
            title: title.or(under.title),
            annotate: annotate.or(under.annotate),
        }
    }

    /// The spec: `file` (a parsed spec file) or the preset (enhanced when neither is given)
    /// first, then every override, checked with [`RenderSpec::validate`].
    pub fn spec(&self, file: Option<RenderSpec>) -> Result<RenderSpec, RenderError> {
        let Overrides {
            preset,
            channel,
            size,
            view,
            azimuth_deg,
            elevation_deg,
            zoom,
            target_mm,
            projection,
            layers,
            threshold_um,
            range_um,
            colormap,
            geometry,
            backend,
            mode,
            z_exaggeration,
            crop_mm,
            clip_plane,
            title,
            annotate,
        } = self;
        let mut spec = match (file, preset) {
            (Some(s), Some(p)) => {
                // A preset replaces the file's look but keeps its channel and framing.
                RenderSpec {
                    channel: s.channel,
                    size: s.size,
                    view: s.view,
                    camera: s.camera,
                    layers: s.layers,
                    crop_mm: s.crop_mm,
                    ..p.spec()
                }
            }
            (Some(s), None) => s,
            (None, p) => p.unwrap_or(Preset::Enhanced).spec(),
        };
        if let Some(c) = channel {
            spec.channel = c.clone();
        }
        spec.channel()?;
        if let Some(s) = size {
            spec.size = *s;
        }
        if let Some(v) = view {
            spec.view = Some(v.clone());
        }
        spec.camera = camera_of(&spec)?;
        if let Some(v) = azimuth_deg {
            spec.camera.azimuth_deg = *v;
        }
        if let Some(v) = elevation_deg {
            spec.camera.elevation_deg = *v;
        }
        // The view stays named only while the camera still looks from it.
        spec.view = spec.view.take().filter(|v| {
            CameraSpec::view(v).is_some_and(|n| {
                (n.azimuth_deg, n.elevation_deg)
                    == (spec.camera.azimuth_deg, spec.camera.elevation_deg)
            })
        });
        if let Some(z) = zoom {
            spec.camera.zoom = *z;
        }
        if let Some(t) = target_mm {
            spec.camera.target_mm = Some(*t);
        }
        if let Some(p) = projection {
            spec.camera.projection = *p;
        }
        if let Some(r) = layers {
            spec.layers = Some(*r);
        }
        if let Some(t) = threshold_um {
            let nominal = if spec.channel == "thickness" {
                60.0
            } else {
                0.0
            };
            let center = spec.transfer.hidden_band_um.map_or(nominal, |b| b[0]);
            spec.transfer.hidden_band_um = (*t != 0.0).then_some([center, *t]);
        }
        if let Some(r) = range_um {
            spec.transfer.range_um = *r;
        }
        if let Some(c) = colormap {
            spec.transfer.colormap = *c;
        }
        if let Some(g) = geometry {
            spec.geometry.overlay = *g;
        }
        if let Some(b) = backend {
            spec.backend = *b;
        }
        if let Some(m) = mode {
            spec.transfer.mode = *m;
        }
        if let Some(k) = z_exaggeration {
            spec.z_exaggeration = *k;
        }
        if let Some(c) = crop_mm {
            spec.crop_mm = Some(*c);
        }
        if let Some(c) = clip_plane {
            spec.clip_plane = Some(*c);
        }
        if let Some(t) = title {
            spec.title = Some(t.clone());
        }
        if let Some(a) = annotate {
            spec.annotate = *a;
        }
        spec.validate()?;
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usage_of(r: Result<Overrides, RenderError>) -> String {
        match r {
            Err(RenderError::Usage(m)) => m,
            other => panic!("expected a usage error, got {other:?}"),
        }
    }

    #[test]
    fn value_parsers() {
        assert_eq!(parse_size("1024x768").unwrap(), [1024, 768]);
        assert!(parse_size("1024").is_err());
        assert_eq!(parse_pair("-30,30").unwrap(), [-30.0, 30.0]);
        assert!(parse_pair("30,-30").is_err());
        assert!(parse_pair("0,inf").is_err());
        assert_eq!(parse_box("0,10,5,6").unwrap(), [0.0, 10.0, 5.0, 6.0]);
        assert!(parse_box("0,10,5").is_err());
        assert_eq!(parse_layers("3..7").unwrap(), [3, 7]);
        assert_eq!(parse_layers("3..=7").unwrap(), [3, 7]);
        assert_eq!(parse_layers("4").unwrap(), [4, 4]);
        assert!(parse_layers("7..3").is_err());
        assert_eq!(parse_clip("0,0,1,2.5").unwrap().offset_mm, 2.5);
    }

    #[test]
    fn a_query_sets_the_spec_it_names() {
        let o = Overrides::from_query(
            "preset=thickness&azimuth=-30.5&elevation=20&zoom=1.5&size=320x240&layers=2..5\
             &range_um=-50%2C150&threshold_um=10&mode=mip&projection=perspective&clip=0,0,1,3\
             &target_mm=12.5,-3,0.25",
            &[],
        )
        .unwrap();
        let s = o.spec(None).unwrap();
        assert_eq!(s.preset, Some(Preset::Thickness));
        assert_eq!(s.channel, "thickness");
        assert_eq!(s.camera.azimuth_deg, -30.5);
        assert_eq!(s.camera.elevation_deg, 20.0);
        assert_eq!(s.camera.zoom, 1.5);
        assert_eq!(s.camera.projection, Projection::Perspective);
        assert_eq!(s.camera.target_mm, Some([12.5, -3.0, 0.25]));
        assert_eq!(s.size, [320, 240]);
        assert_eq!(s.layers, Some([2, 5]));
        assert_eq!(s.transfer.range_um, [-50.0, 150.0]);
        // The thickness preset centres its band on the nominal layer.
        assert_eq!(s.transfer.hidden_band_um, Some([60.0, 10.0]));
        assert_eq!(s.transfer.mode, Mode::Mip);
        assert_eq!(s.clip_plane.map(|c| c.normal), Some([0.0, 0.0, 1.0]));
        // Nothing given: the enhanced preset, as `stereoct render` without flags.
        assert_eq!(
            Overrides::from_query("", &[]).unwrap().spec(None).unwrap(),
            Preset::Enhanced.spec()
        );
    }

    #[test]
    fn bad_queries_say_why() {
        let m = usage_of(Overrides::from_query("azimuth=10&bogus=1", &[]));
        assert!(m.contains("unknown key \"bogus\""), "{m}");
        let m = usage_of(Overrides::from_query("azimuth=ten", &[]));
        assert!(m.starts_with("azimuth: expected a number"), "{m}");
        let m = usage_of(Overrides::from_query("azimuth=NaN", &[]));
        assert!(m.contains("expected a number"), "{m}");
        let m = usage_of(Overrides::from_query("zoom=1&zoom=2", &[]));
        assert!(m.contains("twice"), "{m}");
        let m = usage_of(Overrides::from_query("target_mm=1,2", &[]));
        assert!(m.starts_with("target_mm: expected X,Y,Z"), "{m}");
        let o = Overrides::from_query("target_mm=1,2,3e7", &[]).unwrap();
        assert!(matches!(o.spec(None), Err(RenderError::Usage(m)) if m.contains("target_mm z")));
        let m = usage_of(Overrides::from_query("preset=fancy", &[]));
        assert!(m.contains("unknown preset"), "{m}");
        // Values parse but the spec refuses them.
        let o = Overrides::from_query("elevation=91", &[]).unwrap();
        assert!(matches!(o.spec(None), Err(RenderError::Usage(m)) if m.contains("elevation")));
        let o = Overrides::from_query("channel=geometry", &[]).unwrap();
        assert!(o.spec(None).is_err());
        // Page keys are refused by a render query, passed over in a page URL.
        assert!(Overrides::from_query("layer=3", &[]).is_err());
        let o = Overrides::from_url("http://127.0.0.1:8470/?layer=3&azimuth=15#x").unwrap();
        assert_eq!(o.azimuth_deg, Some(15.0));
    }

    #[test]
    fn flags_win_over_a_url() {
        let url = Overrides::from_url("/?azimuth=15&zoom=2").unwrap();
        let flags = Overrides {
            zoom: Some(3.0),
            ..Overrides::default()
        };
        let o = flags.over(url);
        assert_eq!((o.azimuth_deg, o.zoom), (Some(15.0), Some(3.0)));
    }
}

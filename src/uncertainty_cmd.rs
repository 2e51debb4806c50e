//! `stereoct uncertainty`: the closed-form z uncertainty of a stereo set-up (chapter 2) and
//! the worst case of the build variance metrics (chapter 3).

use std::path::PathBuf;

use serde_json::{Value, json};
use stereoct_ingest::uncertainty::{
    DEFAULT_INTERPOLATION_ERROR_PX, PLATFORM_ACCURACY_FRACTION, StereoSetup, Uncertainty,
    focal_length_px,
};

use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct UncertaintyArgs {
    /// Working distance Z from the cameras to the measurement plane, mm
    #[arg(long, value_name = "MM", allow_hyphen_values = true)]
    distance_mm: Option<f64>,
    /// Stereo baseline B, mm
    #[arg(long, value_name = "MM", allow_hyphen_values = true)]
    baseline_mm: Option<f64>,
    /// Focal length f in pixels (from the calibration)
    #[arg(
        long,
        value_name = "PX",
        allow_hyphen_values = true,
        conflicts_with = "focal_mm"
    )]
    focal_px: Option<f64>,
    /// Focal length of the lens, mm (needs the pixel size: f_px = f_mm / s_p)
    #[arg(long, value_name = "MM", allow_hyphen_values = true)]
    focal_mm: Option<f64>,
    /// Sensor pixel size s_p, um (with --focal-mm)
    #[arg(long, value_name = "UM", allow_hyphen_values = true)]
    pixel_um: Option<f64>,
    /// Calibration reprojection error eps, px
    #[arg(long, value_name = "PX", allow_hyphen_values = true)]
    reprojection_px: Option<f64>,
    /// Sub-pixel interpolation error min_dD, px [default: 0.063, or the store's]
    #[arg(long, value_name = "PX", allow_hyphen_values = true)]
    interp_px: Option<f64>,
    /// Platform drop per layer, um (adds 0.2 % of it to the thickness uncertainty)
    #[arg(long, value_name = "UM", allow_hyphen_values = true)]
    platform_drop_um: Option<f64>,
    /// Take the defaults from this store's calibration and manifest (flags override them)
    #[arg(long, value_name = "STORE")]
    store: Option<PathBuf>,
    /// Print the result as JSON
    #[arg(long)]
    json: bool,
}

/// Where an input came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Source {
    Flag,
    Store,
    Default,
    /// Computed from other inputs (the focal length in pixels from mm and the pixel size).
    Derived,
}

impl Source {
    fn name(self) -> &'static str {
        match self {
            Source::Flag => "flag",
            Source::Store => "store",
            Source::Default => "default",
            Source::Derived => "derived",
        }
    }
}

/// One input: its value and where it came from.
type Input = Option<(f64, Source)>;

fn pick(flag: Option<f64>, store: Option<f64>) -> Input {
    flag.map(|v| (v, Source::Flag))
        .or(store.map(|v| (v, Source::Store)))
}

/// What the store knows: its calibration and manifest.
#[derive(Default)]
struct StoreInputs {
    calibration: Value,
    platform_drop_um: Option<f64>,
}

impl StoreInputs {
    fn get(&self, key: &str) -> Option<f64> {
        self.calibration.get(key).and_then(Value::as_f64)
    }
}

fn check_positive(name: &str, input: Input, store: &Option<PathBuf>) -> Result<(), Failure> {
    if let Some((v, src)) = input
        && !(v.is_finite() && v > 0.0)
    {
        return Err(Failure::Usage(match (src, store) {
            (Source::Store, Some(p)) => format!(
                "{} in {} must be positive, got {v} (override it with {name})",
                store_key(name),
                p.display()
            ),
            _ => format!("{name} must be a positive number, got {v}"),
        }));
    }
    Ok(())
}

/// The store field a flag's default comes from.
fn store_key(flag: &str) -> &'static str {
    match flag {
        "--distance-mm" => "calibration.working_distance_mm",
        "--baseline-mm" => "calibration.baseline_mm",
        "--focal-px" => "calibration.focal_length_px",
        "--pixel-um" => "calibration.pixel_size_um",
        "--reprojection-px" => "calibration.reprojection_error_px",
        "--interp-px" => "calibration.interpolation_error_px",
        "--platform-drop-um" => "manifest.platform_drop_um",
        _ => "?",
    }
}

pub fn run_uncertainty(a: &UncertaintyArgs) -> CmdResult {
    let st = match &a.store {
        Some(path) => {
            let store = crate::open_store(path)?;
            let h = store.header();
            StoreInputs {
                calibration: h.calibration.clone(),
                platform_drop_um: h.manifest.get("platform_drop_um").and_then(Value::as_f64),
            }
        }
        None => StoreInputs::default(),
    };

    let distance = pick(a.distance_mm, st.get("working_distance_mm"));
    let baseline = pick(a.baseline_mm, st.get("baseline_mm"));
    let reprojection = pick(a.reprojection_px, st.get("reprojection_error_px"));
    let interp = pick(a.interp_px, st.get("interpolation_error_px"))
        .or(Some((DEFAULT_INTERPOLATION_ERROR_PX, Source::Default)));
    let pixel = pick(a.pixel_um, st.get("pixel_size_um"));
    let focal_mm = a.focal_mm.map(|v| (v, Source::Flag));
    let focal_px_in = if a.focal_mm.is_some() {
        None
    } else {
        pick(a.focal_px, st.get("focal_length_px"))
    };
    let platform = pick(a.platform_drop_um, st.platform_drop_um);

    for (name, input) in [
        ("--distance-mm", distance),
        ("--baseline-mm", baseline),
        ("--focal-px", focal_px_in),
        ("--focal-mm", focal_mm),
        ("--pixel-um", pixel),
        ("--reprojection-px", reprojection),
        ("--interp-px", interp),
    ] {
        check_positive(name, input, &a.store)?;
    }
    if let Some((v, _)) = platform
        && !(v.is_finite() && v >= 0.0)
    {
        return Err(Failure::Usage(format!(
            "--platform-drop-um must be zero or positive, got {v}"
        )));
    }

    let mut missing = Vec::new();
    if distance.is_none() {
        missing.push("--distance-mm");
    }
    if baseline.is_none() {
        missing.push("--baseline-mm");
    }
    let focal_px = match (focal_px_in, focal_mm, pixel) {
        (Some(f), _, _) => Some(f),
        (None, Some((f, _)), Some((s, _))) => Some((focal_length_px(f, s), Source::Derived)),
        (None, Some(_), None) => {
            missing.push("--pixel-um (needed with --focal-mm)");
            None
        }
        (None, None, _) => {
            missing.push("--focal-px (or --focal-mm with --pixel-um)");
            None
        }
    };
    if reprojection.is_none() {
        missing.push("--reprojection-px");
    }
    let (Some(distance), Some(baseline), Some(focal_px), Some(reprojection), Some(interp)) =
        (distance, baseline, focal_px, reprojection, interp)
    else {
        return Err(Failure::Usage(format!(
            "missing {}{}",
            missing.join(", "),
            if a.store.is_none() {
                " (or --store STORE to take them from a store's calibration)"
            } else {
                ""
            }
        )));
    };

    let setup = StereoSetup {
        working_distance_mm: distance.0,
        baseline_mm: baseline.0,
        focal_length_px: focal_px.0,
        reprojection_error_px: reprojection.0,
        interpolation_error_px: interp.0,
    };
    setup
        .validate()
        .map_err(|e| Failure::Usage(e.to_string()))?;
    let u = Uncertainty::new(&setup, platform.map(|p| p.0));

    if a.json {
        let mut inputs = json!({
            "working_distance_mm": setup.working_distance_mm,
            "baseline_mm": setup.baseline_mm,
            "focal_length_px": setup.focal_length_px,
            "reprojection_error_px": setup.reprojection_error_px,
            "interpolation_error_px": setup.interpolation_error_px,
            "platform_drop_um": platform.map(|p| p.0),
        });
        let src = |i: Input| i.map(|(_, s)| s.name());
        let mut sources = json!({
            "working_distance_mm": src(Some(distance)),
            "baseline_mm": src(Some(baseline)),
            "focal_length_px": src(Some(focal_px)),
            "reprojection_error_px": src(Some(reprojection)),
            "interpolation_error_px": src(Some(interp)),
            "platform_drop_um": src(platform),
        });
        // Every input listed gets its source.
        for (key, input) in [("focal_length_mm", focal_mm), ("pixel_size_um", pixel)] {
            if let Some((v, from)) = input {
                inputs[key] = json!(v);
                sources[key] = json!(from.name());
            }
        }
        let out = json!({
            "z_error_um": u.z_error_um,
            "metric_error_um": u.metric_error_um,
            "metric_error_with_platform_um": u.metric_error_with_platform_um,
            "platform_error_um": u.platform_error_um,
            "z_error_sensitivity_um_per_mm": u.z_error_sensitivity_um_per_mm,
            "inputs": inputs,
            "sources": sources,
            "store": a.store.as_ref().map(|p| p.display().to_string()),
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }

    let tag = |s: Source| match s {
        Source::Flag | Source::Derived => "",
        Source::Store => "  (store)",
        Source::Default => "  (default)",
    };
    println!("stereo z-height uncertainty, Z_error = Z^2 (min_dD + eps) / (B f)");
    println!(
        "  working distance Z     {:>10} mm{}",
        trim(setup.working_distance_mm),
        tag(distance.1)
    );
    println!(
        "  baseline B             {:>10} mm{}",
        trim(setup.baseline_mm),
        tag(baseline.1)
    );
    match (focal_mm, pixel) {
        (Some((f, _)), Some((s, from))) => println!(
            "  focal length f         {:>10.1} px  ({} mm at {} um pixels{})",
            setup.focal_length_px,
            trim(f),
            trim(s),
            if from == Source::Store {
                ", pixel size from the store"
            } else {
                ""
            }
        ),
        _ => println!(
            "  focal length f         {:>10} px{}",
            trim(setup.focal_length_px),
            tag(focal_px.1)
        ),
    }
    println!(
        "  interpolation min_dD   {:>10} px{}",
        trim(setup.interpolation_error_px),
        tag(interp.1)
    );
    println!(
        "  reprojection eps       {:>10} px{}",
        trim(setup.reprojection_error_px),
        tag(reprojection.1)
    );
    println!("pointwise z error        +-{:.2} um", u.z_error_um);
    println!("two-map metric (2x)      +-{:.2} um", u.metric_error_um);
    match (u.metric_error_with_platform_um, platform) {
        (Some(w), Some((p, s))) => println!(
            "with platform            +-{w:.2} um  (+{:.2} um: {} % of the {} um drop{})",
            u.platform_error_um.unwrap_or(0.0),
            trim(PLATFORM_ACCURACY_FRACTION * 100.0),
            trim(p),
            if s == Source::Store {
                ", from the store"
            } else {
                ""
            }
        ),
        _ => println!(
            "with platform            (give --platform-drop-um for the 0.2 % platform term)"
        ),
    }
    println!(
        "sensitivity              {:.4} um per mm of working-distance error",
        u.z_error_sensitivity_um_per_mm
    );
    Ok(())
}

/// A number without trailing zeros.
fn trim(v: f64) -> String {
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

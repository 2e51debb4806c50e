//! Correlation speed, ignored by default (run it in release):
//! `cargo test --release -p stereoct-stereo --test bench -- --ignored --nocapture`, or
//! `stereoct bench --correlate`. `STEREOCT_BENCH_SIZE` (default 1400x1000) and
//! `STEREOCT_BENCH_RUNS` (default 3) set the pair and the runs per case.

use stereoct_stereo::bench::correlate_table;

#[test]
#[ignore = "timing; run in release with --ignored"]
fn bench_correlate() {
    let size: Vec<usize> = std::env::var("STEREOCT_BENCH_SIZE")
        .unwrap_or_else(|_| "1400x1000".into())
        .split('x')
        .filter_map(|s| s.parse().ok())
        .collect();
    let runs: usize = std::env::var("STEREOCT_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    println!(
        "{}",
        correlate_table([size[0], size[1]], runs, None).expect("correlates")
    );
}

#[test]
#[ignore = "timing; run in release with --ignored"]
fn bench_subsets() {
    let (table, _) = stereoct_stereo::bench::subsets_table([1400, 1000]).expect("correlates");
    println!("{table}");
}

//! One-thread timings of every kernel on every SIMD path this CPU has (min of repeats).
//!
//! Run: `DGFUSION_NUM_THREADS=1 cargo run --release --example kernel_timing`. The
//! workloads are those of `benchmarks/` (sizes, not the exact point clouds): the issue's
//! goals are judged there, against the peers; this table compares the paths.
//!
//! `DGFUSION_POINTS=FILE` times the voxel kernels on the rows of `FILE` instead of
//! uniform points: raw little-endian `f32`, 5 columns, such as the benchmark's LiDAR
//! sweep, written by
//! `python -c "import sys; sys.path.insert(0, 'benchmarks'); from bench_ops import lidar_sweeps; lidar_sweeps(300_000).tofile('sweep.bin')"`.
//! The two differ where it matters: a sweep in firing order drops points in runs and
//! revisits cells a beam later, uniform points do neither.

use std::hint::black_box;
use std::time::Instant;

use dgfusion_core::boxes::Box3d;
use dgfusion_core::grouping::{GroupTable, Strategy};
use dgfusion_core::matching::{match_instances_on, Instances};
use dgfusion_core::peaks::top_peaks_on;
use dgfusion_core::simd::{self, Path};
use dgfusion_core::voxel::{dynamic_voxelize_on, voxelize_on, VoxelGrid, Voxels};
use dgfusion_core::{buffers, iou, nms, threads};

/// Deterministic uniform floats in `[0, 1)` (a 64-bit LCG).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next()
    }
}

/// The least wall time (ms) of `repeats` calls of `run` per path, the paths taking
/// turns (load from other processes then hits them alike).
fn min_ms(paths: &[Path], repeats: usize, run: impl Fn(Path)) -> Vec<f64> {
    let mut best = vec![f64::INFINITY; paths.len()];
    for _ in 0..=repeats {
        for (b, &p) in best.iter_mut().zip(paths) {
            let t = Instant::now();
            run(p);
            *b = b.min(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    best
}

fn boxes(rng: &mut Lcg, n: usize, extent: f32) -> Vec<Box3d> {
    (0..n)
        .map(|_| Box3d {
            x: rng.range(-extent, extent),
            y: rng.range(-extent, extent),
            z: 0.0,
            dx: rng.range(0.5, 10.0),
            dy: rng.range(0.5, 3.0),
            dz: 1.6,
            yaw: rng.range(-std::f32::consts::PI, std::f32::consts::PI),
        })
        .collect()
}

/// Hands the voxel buffer back as the Python bindings do when numpy frees it: dropped
/// instead, glibc may unmap and fault in its 19-24 MB on every call (0.5 ms more a call on
/// the development VM), which is not what a caller of the library sees.
fn recycle_voxels(v: dgfusion_core::Result<Voxels>) {
    buffers::recycle(black_box(v).expect("voxelize").voxels);
}

/// Rows of 5 little-endian `f32` from `file` (a panic naming the variable when it has none).
fn read_points(file: &std::ffi::OsStr) -> Vec<f32> {
    let bytes = std::fs::read(file).unwrap_or_else(|e| panic!("DGFUSION_POINTS: cannot read {}: {e}", file.to_string_lossy()));
    if bytes.is_empty() || !bytes.len().is_multiple_of(20) {
        panic!("DGFUSION_POINTS: expected rows of 5 f32 (20 bytes), got {} bytes", bytes.len());
    }
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

fn main() {
    threads::set_num_threads(1).unwrap();
    let mut rng = Lcg(7);
    // 300,000 points of 5 features over the nuScenes range (a third outside it), drawn
    // with DGFUSION_POINTS too: the boxes below come next from the same generator.
    let uniform: Vec<f32> =
        (0..300_000).flat_map(|_| [rng.range(-70.0, 70.0), rng.range(-70.0, 70.0), rng.range(-6.0, 4.0), rng.next(), rng.next()]).collect();
    let (points, source) = match std::env::var_os("DGFUSION_POINTS") {
        Some(file) => {
            let points = read_points(&file);
            let source = format!("the {} points of {}", points.len() / 5, file.to_string_lossy());
            (points, source)
        }
        None => (uniform, "300,000 uniform points".to_string()),
    };
    let range = [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0];
    let voxels = VoxelGrid::new([0.075, 0.075, 0.2], range).unwrap();
    let pillars = VoxelGrid::new([0.2, 0.2, 8.0], range).unwrap();
    // DIPM: 200 x 200, 3/4 of the camera boxes jitter a LiDAR one, 256-wide features.
    let lidar = boxes(&mut rng, 200, 54.0);
    let mut camera = lidar.clone();
    for (i, b) in camera.iter_mut().enumerate() {
        if i < 150 {
            b.x += rng.range(-0.15, 0.15);
            b.y += rng.range(-0.15, 0.15);
        } else {
            (b.x, b.y) = (rng.range(-54.0, 54.0), rng.range(-54.0, 54.0));
        }
    }
    let (lf, cf): (Vec<f32>, Vec<f32>) =
        ((0..200 * 256).map(|_| rng.range(-1.0, 1.0)).collect(), (0..200 * 256).map(|_| rng.range(-1.0, 1.0)).collect());
    let labels = vec![0i64; 200];
    let groups = GroupTable::from_strategy(Strategy::Cbgs);
    let (l, c) = (
        Instances { boxes: &lidar, features: &lf, width: 256, labels: &labels },
        Instances { boxes: &camera, features: &cf, width: 256, labels: &labels },
    );
    // Heatmaps of an untrained head (smooth: few peaks, so window maxima): 10 x 180 x 180.
    let heat: Vec<f32> = (0..10 * 180 * 180).map(|i| ((i % 180) as f32 * 0.01).sin() + ((i / 180 % 180) as f32 * 0.013).cos()).collect();
    let dets = boxes(&mut rng, 1000, 54.0);
    let scores: Vec<f32> = (0..1000).map(|_| rng.next()).collect();

    let paths = simd::available();
    println!("voxel kernels on {source}\n");
    print!("| kernel (one thread, ms) |");
    for p in &paths {
        print!(" {p} |");
    }
    println!(" generic / {} |", paths[paths.len() - 1]);
    println!("|---|{}---|", "---|".repeat(paths.len()));
    type Run<'a> = Box<dyn Fn(Path) + 'a>;
    let rows: Vec<(&str, usize, Run)> = vec![
        ("voxelize 0.075 x 0.075 x 0.2, P=10", 15, Box::new(|p| recycle_voxels(voxelize_on(p, &points, 5, &voxels, 10, 120_000)))),
        ("voxelize pillars 0.2 x 0.2 x 8, P=32", 15, Box::new(|p| recycle_voxels(voxelize_on(p, &points, 5, &pillars, 32, 30_000)))),
        ("dynamic_voxelize 0.075 x 0.075 x 0.2", 15, Box::new(|p| drop(black_box(dynamic_voxelize_on(p, &points, 5, &voxels))))),
        ("DIPM 200 x 200 x 256", 200, Box::new(|p| drop(black_box(match_instances_on(p, &l, &c, 0.7, &groups))))),
        (
            "heatmap peaks 10 x 180 x 180, k=500",
            30,
            Box::new(|p| drop(black_box(top_peaks_on(p, &heat, &[10], 180, 180, 3, 500, f32::NEG_INFINITY)))),
        ),
        ("rotated IoU 1000 x 1000 (one path)", 10, Box::new(|_| drop(black_box(iou::iou_bev_matrix(&dets, &dets))))),
        ("rotated NMS 1000 boxes (one path)", 20, Box::new(|_| drop(black_box(nms::nms_bev(&dets, &scores, 0.2, None, None))))),
    ];
    for (name, repeats, run) in rows {
        let times = min_ms(&paths, repeats, run);
        print!("| {name} |");
        for t in &times {
            print!(" {t:.3} |");
        }
        println!(" {:.2}x |", times[0] / times[times.len() - 1]);
    }
}

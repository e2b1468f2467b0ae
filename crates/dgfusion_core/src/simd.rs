//! The SIMD paths of the kernels and the one place that chooses between them.
//!
//! A kernel is written once, generic over an instruction set `S:` [`Isa`], as a
//! [`Kernel`] whose `run` is `#[inline(always)]`; [`dispatch`] runs it inside a
//! `#[target_feature]` function of the chosen path, so the whole body is compiled for
//! that path's instructions. Everything a kernel calls in its loops must be inlined
//! into it too (`#[inline(always)]`, or intrinsics): an out-of-line call (a function
//! passed by value goes through an `Fn::call` shim LLVM may refuse to inline) is
//! compiled for the x86_64 baseline, where each `mul_add` became a call to `fmaf`.
//!
//! Paths: [`Path::Generic`] (the target's baseline: SSE2 on x86_64, NEON on aarch64),
//! [`Path::Avx2`] (x86-64-v3: AVX2, FMA, BMI2) and [`Path::Avx512`] (AVX-512F on top of
//! it). The best one the CPU has is used unless `DGFUSION_SIMD=generic|avx2|avx512`
//! asks for another: a name that is not a path, or a path this CPU lacks, is an error
//! of [`env_path`] (the Python module refuses to import with it); [`path`] itself never
//! fails and then ignores the variable.
//!
//! The voxeliser, DIPM and the heatmap peaks run through [`dispatch`] (see [`Site`]); the
//! rotated IoU, NMS, the scatter and bilinear sampling are written once for the baseline
//! (branchy `f64` geometry, or memory-bound: the scatter compiled for AVX2 measured the same).
//!
//! Every path gives bit-identical results, except that the FMA paths (AVX2, AVX-512,
//! and the generic path where the target has FMA, as aarch64 does) round `a * b + c`
//! once where the generic x86_64 path rounds the product first ([`Isa::mul_add`]).

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

use crate::error::{Error, Result};

/// Environment variable that overrides the detected path.
pub const ENV_SIMD: &str = "DGFUSION_SIMD";

/// An instruction-set level a kernel can be compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Path {
    Generic,
    Avx2,
    Avx512,
}

impl Path {
    /// Every path, slowest first.
    pub const ALL: [Path; 3] = [Path::Generic, Path::Avx2, Path::Avx512];

    /// The name `DGFUSION_SIMD` takes.
    pub fn name(self) -> &'static str {
        match self {
            Path::Generic => "generic",
            Path::Avx2 => "avx2",
            Path::Avx512 => "avx512",
        }
    }

    /// The path of a name (case and surrounding blanks ignored).
    pub fn parse(name: &str) -> Result<Path> {
        let wanted = name.trim().to_ascii_lowercase();
        Path::ALL
            .into_iter()
            .find(|p| p.name() == wanted)
            .ok_or_else(|| Error::invalid(ENV_SIMD, format!("unknown SIMD path {name:?}; expected one of generic, avx2, avx512")))
    }

    /// Whether [`Isa::mul_add`] rounds once on this path.
    pub fn fuses_multiply_add(self) -> bool {
        self != Path::Generic || TARGET_HAS_FMA
    }

    /// Whether this CPU runs the path.
    pub fn is_available(self) -> bool {
        match self {
            Path::Generic => true,
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") && std::is_x86_feature_detected!("bmi2")
            }
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => Path::Avx2.is_available() && std::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            Path::Avx2 | Path::Avx512 => false,
        }
    }
}

impl std::fmt::Display for Path {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The paths this CPU runs, slowest first (always starts with [`Path::Generic`]).
pub fn available() -> Vec<Path> {
    Path::ALL.into_iter().filter(|p| p.is_available()).collect()
}

/// The fastest path this CPU runs.
pub fn best() -> Path {
    *available().last().unwrap_or(&Path::Generic)
}

/// The path a `DGFUSION_SIMD` value asks for: `None` when unset or blank; an error for
/// an unknown name or a path this CPU lacks.
pub fn requested(value: Option<&str>) -> Result<Option<Path>> {
    let Some(value) = value.filter(|v| !v.trim().is_empty()) else {
        return Ok(None);
    };
    let path = Path::parse(value)?;
    if !path.is_available() {
        let have: Vec<&str> = available().iter().map(|p| p.name()).collect();
        return Err(Error::invalid(ENV_SIMD, format!("this CPU cannot run the {path} path (it runs: {})", have.join(", "))));
    }
    Ok(Some(path))
}

/// [`requested`] for this process's `DGFUSION_SIMD`.
pub fn env_path() -> Result<Option<Path>> {
    requested(std::env::var(ENV_SIMD).ok().as_deref())
}

/// The path the kernels take: `DGFUSION_SIMD` when valid, else [`best`]. Read once.
pub fn path() -> Path {
    static PATH: OnceLock<Path> = OnceLock::new();
    *PATH.get_or_init(|| env_path().ok().flatten().unwrap_or_else(best))
}

/// An instruction set as a type, so a kernel is compiled once per path. A value of it
/// proves that the CPU runs the path: only [`dispatch`] makes the x86 ones.
pub trait Isa: Copy + sealed::Sealed {
    const PATH: Path;
    /// `a * b + c`: rounded once on paths with FMA, else the product is rounded first
    /// (a software `fmaf` would cost ~20x a vector multiply-add).
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

/// The baseline of the target.
#[derive(Clone, Copy)]
pub struct Generic;
/// AVX2 + FMA + BMI2 (x86-64-v3).
#[derive(Clone, Copy)]
pub struct Avx2(());
/// AVX-512F on top of [`Avx2`].
#[derive(Clone, Copy)]
pub struct Avx512(());

mod sealed {
    /// Only this module's types are instruction sets (a kernel trusts `Isa::PATH`).
    pub trait Sealed {}
    impl Sealed for super::Generic {}
    impl Sealed for super::Avx2 {}
    impl Sealed for super::Avx512 {}
}

/// Whether the compilation target itself has fused multiply-add.
const TARGET_HAS_FMA: bool = cfg!(any(target_feature = "fma", target_arch = "aarch64"));

impl Isa for Generic {
    const PATH: Path = Path::Generic;
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        if TARGET_HAS_FMA {
            a.mul_add(b, c)
        } else {
            a * b + c
        }
    }
}

impl Isa for Avx2 {
    const PATH: Path = Path::Avx2;
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl Isa for Avx512 {
    const PATH: Path = Path::Avx512;
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// A kernel written once for every path: its arguments as fields, its body in `run`
/// (which must be `#[inline(always)]`, see the module docs). `isa` may be used to call
/// the path's own `#[target_feature]` functions.
pub trait Kernel {
    type Output;
    /// Where the kernel is dispatched, for [`taken`].
    const SITE: Site;
    /// The widest path worth compiling the kernel for: a wider one asked for runs this
    /// one (and [`taken`] says so).
    const MAX_PATH: Path = Path::Avx512;
    fn run<S: Isa>(self, isa: S) -> Self::Output;
}

/// Runs `kernel` compiled for `path`, or for its [`Kernel::MAX_PATH`] when that is
/// narrower (for [`Path::Generic`] when the CPU lacks `path`, which [`path`] and
/// [`available`] never give).
#[inline]
pub fn dispatch<K: Kernel>(path: Path, kernel: K) -> K::Output {
    let path = resolved::<K>(path);
    TAKEN[K::SITE as usize].store(path as u8 + 1, Ordering::Relaxed);
    match path {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has the path's features (checked above).
        Path::Avx512 => unsafe { run_avx512(kernel) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Path::Avx2 => unsafe { run_avx2(kernel) },
        _ => kernel.run(Generic),
    }
}

/// The path [`dispatch`] runs `K` on when asked for `path` (for callers that shape its
/// input to the path).
#[inline]
pub fn resolved<K: Kernel>(path: Path) -> Path {
    if !path.is_available() {
        Path::Generic
    } else if path as u8 > K::MAX_PATH as u8 {
        K::MAX_PATH
    } else {
        path
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,bmi2")]
unsafe fn run_avx2<K: Kernel>(kernel: K) -> K::Output {
    kernel.run(Avx2(()))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma,bmi2")]
unsafe fn run_avx512<K: Kernel>(kernel: K) -> K::Output {
    kernel.run(Avx512(()))
}

/// The places kernels are dispatched from (named `module.kernel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Site {
    VoxelCellKeys,
    VoxelAssign,
    VoxelFill,
    MatchingFinite,
    MatchingSweep,
    MatchingSimilarity,
    PeaksWindowMax,
}

impl Site {
    pub const ALL: [Site; 7] = [
        Site::VoxelCellKeys,
        Site::VoxelAssign,
        Site::VoxelFill,
        Site::MatchingFinite,
        Site::MatchingSweep,
        Site::MatchingSimilarity,
        Site::PeaksWindowMax,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Site::VoxelCellKeys => "voxel.cell_keys",
            Site::VoxelAssign => "voxel.assign",
            Site::VoxelFill => "voxel.fill",
            Site::MatchingFinite => "matching.finite",
            Site::MatchingSweep => "matching.sweep",
            Site::MatchingSimilarity => "matching.similarity",
            Site::PeaksWindowMax => "peaks.window_max",
        }
    }
}

/// Per site: 0 before its first run, else 1 + the [`Path`] it last ran.
static TAKEN: [AtomicU8; Site::ALL.len()] = [const { AtomicU8::new(0) }; Site::ALL.len()];

/// The path each site last ran in this process (`None`: not run yet).
pub fn taken() -> Vec<(Site, Option<Path>)> {
    Site::ALL.iter().map(|&s| (s, TAKEN[s as usize].load(Ordering::Relaxed).checked_sub(1).map(|p| Path::ALL[p as usize]))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_requests() {
        for p in Path::ALL {
            assert_eq!(Path::parse(p.name()).unwrap(), p);
        }
        assert_eq!(Path::parse(" AVX2 ").unwrap(), Path::Avx2);
        let err = Path::parse("avx").unwrap_err().to_string();
        assert!(err.starts_with("DGFUSION_SIMD:") && err.contains("\"avx\""), "{err}");
        assert_eq!(requested(None).unwrap(), None);
        assert_eq!(requested(Some("  ")).unwrap(), None);
        assert_eq!(requested(Some("generic")).unwrap(), Some(Path::Generic));
        assert!(requested(Some("sse9")).is_err());
        // A path the CPU lacks is refused by name; one it has is granted.
        for p in Path::ALL {
            match requested(Some(p.name())) {
                Ok(got) => assert!(p.is_available() && got == Some(p)),
                Err(e) => assert!(!p.is_available() && e.to_string().contains(p.name()), "{e}"),
            }
        }
        assert_eq!(available()[0], Path::Generic);
        assert!(best().is_available() && available().contains(&path()));
        #[cfg(not(target_arch = "x86_64"))]
        assert_eq!(available(), vec![Path::Generic]);
    }

    struct Probe(f32, f32, f32);

    impl Kernel for Probe {
        type Output = (Path, f32);
        const SITE: Site = Site::MatchingSimilarity;
        #[inline(always)]
        fn run<S: Isa>(self, _: S) -> (Path, f32) {
            (S::PATH, S::mul_add(self.0, self.1, self.2))
        }
    }

    #[test]
    fn dispatch_runs_the_path_asked_for() {
        // 1 + 2^-23 squared is 1 + 2^-22 + 2^-46: fused, the 2^-46 survives the
        // subtraction of 1 + 2^-22; rounded first, it is lost.
        let e = f32::EPSILON;
        let (a, c) = (1.0 + e, -(1.0 + 2.0 * e));
        for p in available() {
            let (ran, v) = dispatch(p, Probe(a, a, c));
            assert_eq!(ran, p);
            assert_eq!(v, if p.fuses_multiply_add() { e * e } else { 0.0 }, "{p}");
            assert!(taken().iter().any(|&(site, last)| site == Site::MatchingSimilarity && last.is_some()));
        }
        // A kernel capped at AVX2 runs its AVX2 build when AVX-512 is asked for.
        struct Capped;
        impl Kernel for Capped {
            type Output = Path;
            const SITE: Site = Site::PeaksWindowMax;
            const MAX_PATH: Path = Path::Avx2;
            #[inline(always)]
            fn run<S: Isa>(self, _: S) -> Path {
                S::PATH
            }
        }
        for p in available() {
            let want = if p == Path::Avx512 { Path::Avx2 } else { p };
            assert_eq!(dispatch(p, Capped), want);
        }
        // A path the CPU lacks falls back to the generic one instead of faulting.
        if let Some(&missing) = Path::ALL.iter().find(|p| !p.is_available()) {
            assert_eq!(dispatch(missing, Probe(1.0, 1.0, 0.0)).0, Path::Generic);
        }
    }
}

//! Small shared helpers: atomic file writes, environment checks.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically: the data goes to a temporary file in the same folder,
/// is flushed to disk and then renamed over `path`, so an interrupted run never leaves a
/// half-written file behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// Encodes an image to PNG in memory and writes it atomically.
pub fn save_png_atomic<P, C>(path: &Path, img: &image::ImageBuffer<P, C>) -> anyhow::Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| anyhow::anyhow!("encoding {}: {e}", path.display()))?;
    write_atomic(path, buf.get_ref())
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}

/// The folder `../shared` beside the crate root, if present. Tests use it for the real LM-O
/// models; see [`shared_or_skip`].
pub fn shared_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared")
}

/// Returns the path of a file under `../shared` if it exists. When it is missing the caller
/// should skip its test: this prints why and returns `None`, unless `IPOSE_REQUIRE_SHARED=1`
/// (as in CI), in which case a missing file is a failure.
pub fn shared_or_skip(rel: &str) -> Option<PathBuf> {
    let p = shared_dir().join(rel);
    if p.exists() {
        return Some(p);
    }
    if std::env::var("IPOSE_REQUIRE_SHARED")
        .map(|v| v == "1")
        .unwrap_or(false)
    {
        panic!("IPOSE_REQUIRE_SHARED=1 but {} is missing", p.display());
    }
    eprintln!("skipped: {} not found", p.display());
    None
}

/// Tunes glibc's allocator for training: large buffers are served from the heap instead of
/// fresh `mmap`s (whose page faults cost ~30% of a step) and freed memory is kept for reuse.
/// A no-op on other platforms. Call once at start-up, before training.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before heavy allocation.
    unsafe {
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_TOP_PAD: i32 = -2;
        const M_MMAP_THRESHOLD: i32 = -3;
        libc::mallopt(M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(M_TOP_PAD, 256 << 20);
    }
}

/// MXCSR bits: flush-to-zero (results) and denormals-are-zero (inputs).
#[cfg(target_arch = "x86_64")]
const MXCSR_FTZ_DAZ: u32 = 0x8040;

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut x = 0u32;
    // SAFETY: stmxcsr stores the 32-bit SSE control register into `x`.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut x, options(nostack)) };
    x
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(x: u32) {
    // SAFETY: ldmxcsr loads a control word read by `mxcsr` with only FTZ/DAZ changed.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &x, options(nostack, readonly)) };
}

/// Restores the caller's and the rayon workers' float modes when dropped.
#[cfg(target_arch = "x86_64")]
struct FloatModeGuard {
    main: u32,
    workers: Vec<u32>,
}

#[cfg(target_arch = "x86_64")]
impl Drop for FloatModeGuard {
    fn drop(&mut self) {
        let workers = &self.workers;
        rayon::broadcast(|ctx| set_mxcsr(workers[ctx.index()]));
        set_mxcsr(self.main);
    }
}

/// Runs `f` with subnormal floats flushed to zero on this thread and on every rayon worker
/// (x86 MXCSR FTZ + DAZ), restoring the previous modes afterwards; a plain call elsewhere.
///
/// Training drives Adam's second moments (and a few gradients) below 1.2·10⁻³⁸, where x86
/// arithmetic is about 100× slower: measured on the coordinate network, Adam went from 4 to
/// 39 ms per step after 3000 steps. Values that small change no update measurably.
pub fn with_flushed_denormals<T>(f: impl FnOnce() -> T) -> T {
    #[cfg(target_arch = "x86_64")]
    {
        // Workers first: the pool may start here, and new threads inherit the caller's mode.
        let workers = rayon::broadcast(|_| {
            let old = mxcsr();
            set_mxcsr(old | MXCSR_FTZ_DAZ);
            old
        });
        let main = mxcsr();
        set_mxcsr(main | MXCSR_FTZ_DAZ);
        let _guard = FloatModeGuard { main, workers };
        f()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        f()
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn subnormals_are_flushed_inside_and_kept_outside() {
        use std::hint::black_box;
        let tiny = || black_box(1e-36f32) * black_box(1e-3f32);
        assert!(tiny() > 0.0, "IEEE subnormal expected outside");
        let inside = super::with_flushed_denormals(|| {
            let workers: Vec<f32> = rayon::broadcast(|_| tiny());
            (tiny(), workers)
        });
        if cfg!(target_arch = "x86_64") {
            assert_eq!(inside.0, 0.0);
            assert!(inside.1.iter().all(|&v| v == 0.0));
        }
        assert!(tiny() > 0.0, "mode not restored");
        assert!(rayon::broadcast(|_| tiny()).iter().all(|&v| v > 0.0));
    }
}

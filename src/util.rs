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

//! COCO run-length encoding of binary masks, as in the BOP default detections and
//! pycocotools (`maskApi.c`): pixels in column-major order (down each column, then the next
//! column), counts alternate runs of 0s and 1s starting with 0s (a mask starting with a set
//! pixel begins with a count of 0). The compressed string form packs each count (counts
//! after the second as differences to the count two before) into 5-bit groups, least
//! significant first, each as the character `48 + group` with bit 5 meaning "more follows".

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::mask::Mask;

#[derive(Debug, Error, PartialEq)]
pub enum RleError {
    #[error("RLE counts cover {got} pixels, the {w}×{h} mask has {want}")]
    Length { got: u64, want: u64, w: u32, h: u32 },
    #[error("RLE string: {0}")]
    BadString(String),
    #[error("RLE size {0}×{1} is too large")]
    TooLarge(u32, u32),
}

/// Largest mask an RLE may describe (pixels), so a corrupt size cannot allocate without bound.
pub const MAX_RLE_PIXELS: u64 = 1 << 28;

/// A COCO RLE: image size and run lengths.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rle {
    pub height: u32,
    pub width: u32,
    pub counts: Vec<u32>,
}

/// Run lengths of a mask in COCO order.
pub fn encode(mask: &Mask) -> Rle {
    let (w, h) = (mask.width as usize, mask.height as usize);
    let mut counts = Vec::new();
    let mut cur = false;
    let mut run = 0u32;
    for x in 0..w {
        for y in 0..h {
            let v = mask.data[y * w + x];
            if v != cur {
                counts.push(run);
                run = 0;
                cur = v;
            }
            run += 1;
        }
    }
    counts.push(run);
    Rle {
        height: mask.height,
        width: mask.width,
        counts,
    }
}

/// An error unless the RLE's counts cover its image exactly and the image is at most
/// [`MAX_RLE_PIXELS`]: what [`decode`] needs, checked without decoding.
pub fn check(rle: &Rle) -> Result<(), RleError> {
    let (w, h) = (rle.width, rle.height);
    let want = w as u64 * h as u64;
    if want > MAX_RLE_PIXELS {
        return Err(RleError::TooLarge(w, h));
    }
    let got: u64 = rle.counts.iter().map(|&c| c as u64).sum();
    if got != want {
        return Err(RleError::Length { got, want, w, h });
    }
    Ok(())
}

/// The mask of an RLE; the counts must cover the image exactly ([`check`]).
pub fn decode(rle: &Rle) -> Result<Mask, RleError> {
    check(rle)?;
    let (w, h) = (rle.width, rle.height);
    let mut m = Mask::new(w, h);
    let mut i = 0usize;
    let mut v = false;
    for &c in &rle.counts {
        if v {
            for k in i..i + c as usize {
                let (x, y) = (k / h as usize, k % h as usize);
                m.data[y * w as usize + x] = true;
            }
        }
        i += c as usize;
        v = !v;
    }
    Ok(m)
}

/// pycocotools' compressed string of run lengths (`rleToString`).
pub fn counts_to_string(counts: &[u32]) -> String {
    let mut s = String::new();
    for i in 0..counts.len() {
        let mut x = counts[i] as i64;
        if i > 2 {
            x -= counts[i - 2] as i64;
        }
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            s.push((c + 48) as char);
            if !more {
                break;
            }
        }
    }
    s
}

/// Run lengths from pycocotools' compressed string (`rleFrString`); a count that comes out
/// negative or too large, or a character outside the alphabet, is an error.
pub fn counts_from_string(s: &str) -> Result<Vec<u32>, RleError> {
    let b = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0;
    while p < b.len() {
        let (mut x, mut k) = (0i64, 0u32);
        loop {
            let Some(&ch) = b.get(p) else {
                return Err(RleError::BadString("ends inside a count".into()));
            };
            if !(48..48 + 64).contains(&ch) {
                return Err(RleError::BadString(format!(
                    "character {:?} at {p} is not an RLE digit",
                    ch as char
                )));
            }
            if k >= 12 {
                return Err(RleError::BadString(format!("count at {p} is too long")));
            }
            let c = (ch - 48) as i64;
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        let m = counts.len();
        if m > 2 {
            x += counts[m - 2] as i64;
        }
        if !(0..=u32::MAX as i64).contains(&x) {
            return Err(RleError::BadString(format!(
                "count {x} at {} is out of range",
                m
            )));
        }
        counts.push(x as u32);
    }
    Ok(counts)
}

/// The JSON form: `{"size": [h, w], "counts": "…"}` (compressed, as written) or with counts as
/// a list of numbers (uncompressed COCO RLE, read too).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RleJson {
    pub size: [u32; 2],
    pub counts: RleCounts,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RleCounts {
    Compressed(String),
    Plain(Vec<u32>),
}

impl RleJson {
    pub fn from_mask(mask: &Mask) -> Self {
        let r = encode(mask);
        Self {
            size: [r.height, r.width],
            counts: RleCounts::Compressed(counts_to_string(&r.counts)),
        }
    }
    pub fn to_mask(&self) -> Result<Mask, RleError> {
        decode(&self.to_rle()?)
    }

    /// The run lengths, checked to cover the mask's size ([`check`]), not decoded.
    pub fn to_rle(&self) -> Result<Rle, RleError> {
        let counts = match &self.counts {
            RleCounts::Compressed(s) => counts_from_string(s)?,
            RleCounts::Plain(v) => v.clone(),
        };
        let r = Rle {
            height: self.size[0],
            width: self.size[1],
            counts,
        };
        check(&r)?;
        Ok(r)
    }
}

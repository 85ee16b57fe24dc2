//! The BOP19 results format: `scene_id,im_id,obj_id,score,R,t,time` with R as 9 row-major
//! values and t as 3 values (mm), separated by spaces; time in seconds (the same for all
//! estimates of an image, or -1).

use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::base::pose::{pose_from_rt, pose_to_rt, Pose};

#[derive(Debug, Clone, PartialEq)]
pub struct BopResult {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub score: f64,
    pub pose: Pose,
    pub time: f64,
}

pub const HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

pub fn to_csv(results: &[BopResult]) -> String {
    let mut s = String::from(HEADER);
    s.push('\n');
    for r in results {
        let (rm, t) = pose_to_rt(&r.pose);
        let rs: Vec<String> = rm.iter().map(|v| format!("{v:.8}")).collect();
        let ts: Vec<String> = t.iter().map(|v| format!("{v:.6}")).collect();
        s.push_str(&format!(
            "{},{},{},{:.6},{},{},{:.6}\n",
            r.scene_id,
            r.im_id,
            r.obj_id,
            r.score,
            rs.join(" "),
            ts.join(" "),
            r.time
        ));
    }
    s
}

pub fn write_csv(path: &Path, results: &[BopResult]) -> Result<()> {
    crate::util::write_atomic(path, to_csv(results).as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// Parses a results CSV by the format's rules; errors name the line.
pub fn parse_csv(text: &str) -> Result<Vec<BopResult>> {
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim() == HEADER => {}
        other => bail!("line 1: expected header '{HEADER}', found {other:?}"),
    }
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let ln = i + 2;
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 7 {
            bail!("line {ln}: {} fields, expected 7", f.len());
        }
        let num = |s: &str, what: &str| -> Result<f64> {
            s.trim()
                .parse::<f64>()
                .with_context(|| format!("line {ln}: bad {what} '{s}'"))
        };
        let ids: Vec<u32> = f[..3]
            .iter()
            .map(|s| {
                s.trim()
                    .parse::<u32>()
                    .with_context(|| format!("line {ln}: bad id '{s}'"))
            })
            .collect::<Result<_>>()?;
        let r: Vec<f64> = f[4]
            .split_whitespace()
            .map(|v| num(v, "R"))
            .collect::<Result<_>>()?;
        let t: Vec<f64> = f[5]
            .split_whitespace()
            .map(|v| num(v, "t"))
            .collect::<Result<_>>()?;
        if r.len() != 9 || t.len() != 3 {
            bail!(
                "line {ln}: R needs 9 and t 3 values, got {} and {}",
                r.len(),
                t.len()
            );
        }
        let rr: [f64; 9] = r.try_into().unwrap();
        let m = nalgebra::Matrix3::from_row_slice(&rr);
        if ((m * m.transpose()) - nalgebra::Matrix3::identity())
            .abs()
            .max()
            > 1e-4
            || (m.determinant() - 1.0).abs() > 1e-4
        {
            bail!("line {ln}: R is not a rotation");
        }
        out.push(BopResult {
            scene_id: ids[0],
            im_id: ids[1],
            obj_id: ids[2],
            score: num(f[3], "score")?,
            pose: pose_from_rt(&rr, &t.try_into().unwrap()),
            time: num(f[6], "time")?,
        });
    }
    Ok(out)
}

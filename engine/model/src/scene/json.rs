//! The native scene format, `scene.json` (`cvrecon-scene/1`).
//!
//! ```json
//! {
//!   "format": "cvrecon-scene/1",
//!   "name": "case-a",
//!   "width": 640, "height": 480,
//!   "intrinsics": { "fx": 577.87, "fy": 577.87, "cx": 319.5, "cy": 239.5,
//!                   "K": [[577.87, 0, 319.5], [0, 577.87, 239.5], [0, 0, 1]] },
//!   "depth_scale": 1000.0,
//!   "frames": [
//!     { "color": "color/000000.png", "depth": "depth/000000.png",
//!       "pose_cam_to_world": [[r00, r01, r02, tx], [r10, r11, r12, ty],
//!                             [r20, r21, r22, tz], [0, 0, 0, 1]] }
//!   ]
//! }
//! ```
//!
//! * `format` is optional; when present it must be `cvrecon-scene/1`.
//! * `name` is optional (default: the folder name).
//! * `width`/`height` are optional; when present every colour image must
//!   have exactly that size.
//! * `intrinsics`: an object with `K` (3×3, row-major) and/or `fx`, `fy`,
//!   `cx`, `cy`; `K` wins and, if both are given, they must agree. A bare
//!   3×3 array is accepted too. K belongs to the colour images as stored.
//! * `depth_scale`: depth PNG units per metre (optional).
//! * `frames[i]`: `color` (required), `depth` (optional), paths relative to
//!   the folder of scene.json (or absolute); `pose_cam_to_world` (4×4,
//!   row-major, OpenCV camera: x right, y down, z forward; metres).
//!   Frame `i` is frame index `i` everywhere in the engine.
//! * Python's `NaN`/`Infinity` tokens are accepted (as non-finite values, so
//!   validation can name the frame); so is `null` in a pose.

use super::{RawFrame, RawScene, SceneError, SceneFormat, SceneResult};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The format tag this reader accepts.
pub const FORMAT: &str = "cvrecon-scene/1";

/// Replaces the non-JSON tokens `NaN`, `Infinity`, `-Infinity` (outside
/// strings) with `null`.
fn sanitize(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let mut in_str = false;
    let mut start = 0;
    while i < b.len() {
        let c = b[i];
        if in_str {
            if c == b'\\' {
                i += 2;
                continue;
            }
            if c == b'"' {
                in_str = false;
            }
            i += 1;
            continue;
        }
        if c == b'"' {
            in_str = true;
            i += 1;
            continue;
        }
        let rest = &text[i..];
        let tok = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t));
        if let Some(t) = tok {
            out.push_str(&text[start..i]);
            out.push_str("null");
            i += t.len();
            start = i;
            continue;
        }
        i += 1;
    }
    out.push_str(&text[start..]);
    out
}

fn num(v: &Value) -> Option<f64> {
    match v {
        Value::Null => Some(f64::NAN),
        Value::Number(n) => n.as_f64(),
        _ => None,
    }
}

fn matrix<const R: usize, const C: usize>(
    v: &Value,
    file: &Path,
    field: &str,
) -> SceneResult<[[f64; C]; R]> {
    let err = || {
        SceneError::parse(
            file,
            None,
            format!("`{field}` must be a {R}x{C} array of numbers"),
        )
    };
    let rows = v.as_array().ok_or_else(err)?;
    if rows.len() != R {
        return Err(err());
    }
    let mut out = [[0.0; C]; R];
    for (r, row) in rows.iter().enumerate() {
        let row = row.as_array().ok_or_else(err)?;
        if row.len() != C {
            return Err(err());
        }
        for (c, x) in row.iter().enumerate() {
            out[r][c] = num(x).ok_or_else(err)?;
        }
    }
    Ok(out)
}

fn resolve(dir: &Path, p: &str) -> PathBuf {
    let p = Path::new(p);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        dir.join(p)
    }
}

fn intrinsics(v: &Value, file: &Path) -> SceneResult<[[f64; 3]; 3]> {
    if v.is_array() {
        return matrix::<3, 3>(v, file, "intrinsics");
    }
    let obj = v.as_object().ok_or_else(|| {
        SceneError::parse(file, None, "`intrinsics` must be an object or a 3x3 array")
    })?;
    let field = |name: &str| -> SceneResult<Option<f64>> {
        match obj.get(name) {
            None => Ok(None),
            Some(x) => x.as_f64().map(Some).ok_or_else(|| {
                SceneError::parse(file, None, format!("`intrinsics.{name}` must be a number"))
            }),
        }
    };
    let (fx, fy, cx, cy) = (field("fx")?, field("fy")?, field("cx")?, field("cy")?);
    if let Some(k) = obj.get("K") {
        let k = matrix::<3, 3>(k, file, "intrinsics.K")?;
        for (name, val, kv) in [
            ("fx", fx, k[0][0]),
            ("fy", fy, k[1][1]),
            ("cx", cx, k[0][2]),
            ("cy", cy, k[1][2]),
        ] {
            if let Some(val) = val {
                if (val - kv).abs() > 1e-6 * kv.abs().max(1.0) {
                    return Err(SceneError::parse(
                        file,
                        None,
                        format!("`intrinsics.{name}` = {val} disagrees with `intrinsics.K` ({kv})"),
                    ));
                }
            }
        }
        return Ok(k);
    }
    match (fx, fy, cx, cy) {
        (Some(fx), Some(fy), Some(cx), Some(cy)) => {
            Ok([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        }
        _ => Err(SceneError::parse(
            file,
            None,
            "`intrinsics` needs `K` or all of fx, fy, cx, cy",
        )),
    }
}

/// Reads a scene.json file (no validation beyond syntax; see [`super::Scene::load`]).
pub(crate) fn read(file: &Path) -> SceneResult<RawScene> {
    let text = std::fs::read_to_string(file).map_err(|e| SceneError::io(file, e))?;
    let v: Value = serde_json::from_str(&sanitize(&text))
        .map_err(|e| SceneError::parse(file, Some(e.line()), e.to_string()))?;
    let obj = v
        .as_object()
        .ok_or_else(|| SceneError::parse(file, None, "top level must be an object"))?;
    if let Some(f) = obj.get("format") {
        if f.as_str() != Some(FORMAT) {
            return Err(SceneError::parse(
                file,
                None,
                format!("format is {f}, this build reads \"{FORMAT}\""),
            ));
        }
    }
    let dir = file.parent().map(Path::to_path_buf).unwrap_or_default();
    let name = obj
        .get("name")
        .and_then(Value::as_str)
        .map(str::to_string)
        .unwrap_or_else(|| {
            dir.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        });
    let dim = |key: &str| -> SceneResult<Option<u32>> {
        match obj.get(key) {
            None => Ok(None),
            Some(x) => x
                .as_u64()
                .and_then(|x| u32::try_from(x).ok())
                .map(Some)
                .ok_or_else(|| {
                    SceneError::parse(file, None, format!("`{key}` must be a positive integer"))
                }),
        }
    };
    let declared_size = match (dim("width")?, dim("height")?) {
        (Some(w), Some(h)) => Some((w, h)),
        (None, None) => None,
        _ => {
            return Err(SceneError::parse(
                file,
                None,
                "give both `width` and `height`, or neither",
            ))
        }
    };
    let k = intrinsics(
        obj.get("intrinsics")
            .ok_or_else(|| SceneError::parse(file, None, "missing `intrinsics`"))?,
        file,
    )?;
    let depth_scale = match obj.get("depth_scale") {
        None | Some(Value::Null) => None,
        Some(x) => Some(
            x.as_f64()
                .ok_or_else(|| SceneError::parse(file, None, "`depth_scale` must be a number"))?
                as f32,
        ),
    };
    let frames_v = obj
        .get("frames")
        .and_then(Value::as_array)
        .ok_or_else(|| SceneError::parse(file, None, "missing `frames` array"))?;
    let mut frames = Vec::with_capacity(frames_v.len());
    for (i, fv) in frames_v.iter().enumerate() {
        let field = format!("frames[{i}]");
        let fo = fv
            .as_object()
            .ok_or_else(|| SceneError::parse(file, None, format!("`{field}` must be an object")))?;
        let color = fo.get("color").and_then(Value::as_str).ok_or_else(|| {
            SceneError::parse(file, None, format!("`{field}.color` must be a path string"))
        })?;
        let depth = match fo.get("depth") {
            None | Some(Value::Null) => None,
            Some(d) => Some(resolve(
                &dir,
                d.as_str().ok_or_else(|| {
                    SceneError::parse(file, None, format!("`{field}.depth` must be a path string"))
                })?,
            )),
        };
        let pose_field = format!("{field}.pose_cam_to_world");
        let pose = matrix::<4, 4>(
            fo.get("pose_cam_to_world")
                .ok_or_else(|| SceneError::parse(file, None, format!("missing `{pose_field}`")))?,
            file,
            &pose_field,
        )?;
        frames.push(RawFrame {
            id: i.to_string(),
            color_path: resolve(&dir, color),
            depth_path: depth,
            pose,
            pose_source: format!("`{}` {pose_field}", file.display()),
        });
    }
    Ok(RawScene {
        name,
        format: SceneFormat::Json,
        declared_size,
        intrinsics: k,
        depth_scale,
        frames,
    })
}

/// One frame for [`write()`]: colour path, optional depth path, camera-to-world pose.
pub type FrameSpec = (String, Option<String>, [[f64; 4]; 4]);

/// Writes a scene.json for `frames` (paths written as given); used by the
/// tests and by tools that convert captures to the native format.
pub fn write(
    file: &Path,
    name: &str,
    size: (u32, u32),
    k: &[[f64; 3]; 3],
    frames: &[FrameSpec],
) -> SceneResult<()> {
    let frames: Vec<Value> = frames
        .iter()
        .map(|(c, d, p)| {
            let pose: Vec<Value> = p
                .iter()
                .map(|row| Value::Array(row.iter().map(|x| json_num(*x)).collect()))
                .collect();
            let mut m = serde_json::Map::new();
            m.insert("color".into(), Value::String(c.clone()));
            if let Some(d) = d {
                m.insert("depth".into(), Value::String(d.clone()));
            }
            m.insert("pose_cam_to_world".into(), Value::Array(pose));
            Value::Object(m)
        })
        .collect();
    let kv: Vec<Value> = k
        .iter()
        .map(|row| Value::Array(row.iter().map(|x| json_num(*x)).collect()))
        .collect();
    let v = serde_json::json!({
        "format": FORMAT,
        "name": name,
        "width": size.0,
        "height": size.1,
        "intrinsics": { "fx": json_num(k[0][0]), "fy": json_num(k[1][1]), "cx": json_num(k[0][2]), "cy": json_num(k[1][2]), "K": kv },
        "frames": frames,
    });
    let text = serde_json::to_string_pretty(&v)
        .map_err(|e| SceneError::parse(file, None, e.to_string()))?;
    std::fs::write(file, text).map_err(|e| SceneError::io(file, e))
}

fn json_num(x: f64) -> Value {
    serde_json::Number::from_f64(x)
        .map(Value::Number)
        .unwrap_or(Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sanitize_replaces_python_tokens_outside_strings() {
        let s = sanitize(r#"{"a": [NaN, -Infinity, Infinity], "b": "NaN \" Infinity"}"#);
        assert_eq!(s, r#"{"a": [null, null, null], "b": "NaN \" Infinity"}"#);
    }
}

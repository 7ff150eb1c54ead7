//! Mesh and volume output: binary little-endian PLY (with optional
//! area-weighted vertex normals) and a safetensors dump of the dense TSDF
//! volume. Every file is written atomically: into a temporary file in the
//! target folder, flushed and synced, then renamed over the target; on any
//! error the temporary file is removed, so a partial file never appears.

use super::Mesh;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

fn io_err(path: &Path, source: io::Error) -> Error {
    Error::Io {
        path: path.display().to_string(),
        source,
    }
}

fn temp_path(path: &Path) -> PathBuf {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let seq = SEQ.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp-{}-{seq}", std::process::id()))
}

/// Writes `path` atomically with `body` (see the module docs).
pub fn write_atomic(
    path: &Path,
    body: impl FnOnce(&mut BufWriter<File>) -> io::Result<()>,
) -> Result<()> {
    let tmp = temp_path(path);
    let result = (|| -> io::Result<()> {
        let f = File::options().write(true).create_new(true).open(&tmp)?;
        let mut w = BufWriter::new(f);
        body(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    match result {
        Ok(()) => Ok(()),
        Err(e) => {
            // Best effort: the temporary file may not exist.
            let _ = std::fs::remove_file(&tmp);
            Err(io_err(path, e))
        }
    }
}

/// `(b − a) × (c − a)` of face `f` in f64 (twice its area as length), or
/// `None` if it indexes past the vertices.
pub(crate) fn face_cross(mesh: &Mesh, f: &[u32; 3]) -> Option<[f64; 3]> {
    let v = |i: u32| mesh.vertices.get(i as usize).map(|p| p.map(f64::from));
    let (a, b, c) = (v(f[0])?, v(f[1])?, v(f[2])?);
    let d1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let d2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    Some([
        d1[1] * d2[2] - d1[2] * d2[1],
        d1[2] * d2[0] - d1[0] * d2[2],
        d1[0] * d2[1] - d1[1] * d2[0],
    ])
}

/// Per-vertex normals: the sum of the adjacent faces' `(b − a) × (c − a)`
/// (area-weighted, as Open3D's `compute_vertex_normals`), normalised; zero
/// for a vertex without faces of non-zero area.
pub fn vertex_normals(mesh: &Mesh) -> Vec<[f32; 3]> {
    let mut acc = vec![[0f64; 3]; mesh.vertices.len()];
    for f in &mesh.faces {
        let Some(n) = face_cross(mesh, f) else {
            continue;
        };
        for &i in f {
            for k in 0..3 {
                acc[i as usize][k] += n[k];
            }
        }
    }
    acc.into_iter()
        .map(|n| {
            let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
            if l > 0.0 {
                n.map(|x| (x / l) as f32)
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// Writes `mesh` as binary little-endian PLY: `element vertex` with float
/// x, y, z (and nx, ny, nz from [`vertex_normals`] if `normals`), `element
/// face` with `list uchar int vertex_indices`.
pub fn write_ply(path: impl AsRef<Path>, mesh: &Mesh, normals: bool) -> Result<()> {
    write_ply_with(path, mesh, normals, None)
}

/// [`write_ply`] with optional per-vertex colours (`uchar red, green,
/// blue` after the float properties).
pub fn write_ply_with(
    path: impl AsRef<Path>,
    mesh: &Mesh,
    normals: bool,
    colors: Option<&[[u8; 3]]>,
) -> Result<()> {
    let path = path.as_ref();
    let nv = mesh.vertices.len();
    if nv > i32::MAX as usize {
        return Err(Error::invalid(
            path.display().to_string(),
            "too many vertices for int indices",
        ));
    }
    if let Some(f) = mesh
        .faces
        .iter()
        .find(|f| f.iter().any(|&i| i as usize >= nv))
    {
        return Err(Error::invalid(
            path.display().to_string(),
            format!("face {f:?} indexes past the {nv} vertices"),
        ));
    }
    if let Some(c) = colors.filter(|c| c.len() != nv) {
        return Err(Error::invalid(
            path.display().to_string(),
            format!("{} colours for {nv} vertices", c.len()),
        ));
    }
    let nrm = if normals {
        Some(vertex_normals(mesh))
    } else {
        None
    };
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment cvrecon marching cubes\nelement vertex {nv}\n\
         property float x\nproperty float y\nproperty float z\n"
    );
    if normals {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    header.push_str(&format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.faces.len()
    ));
    write_atomic(path, |w| {
        w.write_all(header.as_bytes())?;
        for (i, v) in mesh.vertices.iter().enumerate() {
            w.write_all(bytemuck::cast_slice(v))?;
            if let Some(n) = &nrm {
                w.write_all(bytemuck::cast_slice(&n[i]))?;
            }
            if let Some(c) = colors {
                w.write_all(&c[i])?;
            }
        }
        for f in &mesh.faces {
            w.write_all(&[3u8])?;
            for &i in f {
                w.write_all(&(i as i32).to_le_bytes())?;
            }
        }
        Ok(())
    })
}

/// A PLY read back: the mesh, and the normals and colours if it has them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlyData {
    pub mesh: Mesh,
    pub normals: Option<Vec<[f32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
}

/// Reads a binary little-endian PLY of the layout [`write_ply`] writes.
/// Returns the mesh and the normals if the file has nx, ny, nz.
pub fn read_ply(path: impl AsRef<Path>) -> Result<(Mesh, Option<Vec<[f32; 3]>>)> {
    let d = read_ply_data(path)?;
    Ok((d.mesh, d.normals))
}

/// Reads a binary little-endian PLY: vertex properties float or uchar, x y
/// z (float) among them, optional float nx ny nz and uchar red green blue;
/// faces as a list of 3 int or uint indices with a uchar count.
pub fn read_ply_data(path: impl AsRef<Path>) -> Result<PlyData> {
    let path = path.as_ref();
    let bad = |reason: String| Error::invalid(path.display().to_string(), reason);
    let f = File::open(path).map_err(|e| io_err(path, e))?;
    let mut r = BufReader::new(f);
    let mut line = String::new();
    let mut nv = 0usize;
    let mut nf = 0usize;
    // (name, byte offset, is float)
    let mut props: Vec<(String, usize, bool)> = Vec::new();
    let mut stride = 0usize;
    let mut element = String::new();
    let mut format_ok = false;
    loop {
        line.clear();
        if r.read_line(&mut line).map_err(|e| io_err(path, e))? == 0 {
            return Err(bad("header ends before end_header".into()));
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["ply"] | ["comment", ..] | ["obj_info", ..] | [] => {}
            ["format", "binary_little_endian", "1.0"] => format_ok = true,
            ["format", ..] => return Err(bad(format!("unsupported {}", line.trim()))),
            ["element", name, n] => {
                let n: usize = n
                    .parse()
                    .map_err(|_| bad(format!("bad count in `{}`", line.trim())))?;
                element = name.to_string();
                match *name {
                    "vertex" => nv = n,
                    "face" => nf = n,
                    _ => return Err(bad(format!("unsupported element `{name}`"))),
                }
            }
            ["property", ty @ ("float" | "float32" | "uchar" | "uint8"), name]
                if element == "vertex" =>
            {
                let float = ty.starts_with("float");
                props.push((name.to_string(), stride, float));
                stride += if float { 4 } else { 1 };
            }
            ["property", "list", "uchar" | "uint8", "int" | "uint" | "int32" | "uint32", _]
                if element == "face" => {}
            ["end_header"] => break,
            _ => return Err(bad(format!("unsupported header line `{}`", line.trim()))),
        }
    }
    let at = |name: &str, float: bool| {
        props
            .iter()
            .find(|p| p.0 == name && p.2 == float)
            .map(|p| p.1)
    };
    let (Some(x), Some(y), Some(z), true) =
        (at("x", true), at("y", true), at("z", true), format_ok)
    else {
        return Err(bad("needs binary_little_endian with float x, y, z".into()));
    };
    let all3 =
        |a: &str, b: &str, c: &str, float: bool| match (at(a, float), at(b, float), at(c, float)) {
            (Some(a), Some(b), Some(c)) => Some([a, b, c]),
            _ => None,
        };
    let nidx = all3("nx", "ny", "nz", true);
    let cidx = all3("red", "green", "blue", false);
    let bytes = nv
        .checked_mul(stride)
        .ok_or_else(|| bad(format!("{nv} vertices overflow")))?;
    let mut buf = vec![0u8; bytes];
    r.read_exact(&mut buf).map_err(|e| io_err(path, e))?;
    let f32_at =
        |row: &[u8], o: usize| f32::from_le_bytes([row[o], row[o + 1], row[o + 2], row[o + 3]]);
    let mut out = PlyData {
        normals: nidx.map(|_| Vec::with_capacity(nv)),
        colors: cidx.map(|_| Vec::with_capacity(nv)),
        ..Default::default()
    };
    for row in buf.chunks_exact(stride.max(1)).take(nv) {
        out.mesh
            .vertices
            .push([f32_at(row, x), f32_at(row, y), f32_at(row, z)]);
        if let (Some(n), Some(ix)) = (out.normals.as_mut(), nidx) {
            n.push(ix.map(|o| f32_at(row, o)));
        }
        if let (Some(c), Some(ix)) = (out.colors.as_mut(), cidx) {
            c.push(ix.map(|o| row[o]));
        }
    }
    let mut fb = [0u8; 13];
    for _ in 0..nf {
        r.read_exact(&mut fb[..1]).map_err(|e| io_err(path, e))?;
        if fb[0] != 3 {
            return Err(bad(format!("face with {} vertices", fb[0])));
        }
        r.read_exact(&mut fb[1..13]).map_err(|e| io_err(path, e))?;
        let idx = |k: usize| {
            i32::from_le_bytes([fb[1 + 4 * k], fb[2 + 4 * k], fb[3 + 4 * k], fb[4 + 4 * k]])
        };
        let f = [idx(0), idx(1), idx(2)];
        if f.iter().any(|&i| i < 0 || i as usize >= nv) {
            return Err(bad(format!("face {f:?} indexes past the {nv} vertices")));
        }
        out.mesh.faces.push(f.map(|i| i as u32));
    }
    Ok(out)
}

/// Writes the dense TSDF volume as safetensors: `tsdf` f32 `[nx, ny, nz]`
/// (T[x, y, z], NaN where no voxel), `origin` f32 `[3]` (world position of
/// index 0), `voxel_size` f32 `[1]`.
pub fn write_tsdf(
    path: impl AsRef<Path>,
    volume: &[f32],
    dims: [u32; 3],
    origin: [f32; 3],
    voxel_size: f32,
) -> Result<()> {
    let path = path.as_ref();
    let n: usize = dims.iter().map(|&d| d as usize).product();
    if volume.len() != n {
        return Err(Error::invalid(
            path.display().to_string(),
            format!("{} TSDF values for dims {dims:?}", volume.len()),
        ));
    }
    let st =
        |e: safetensors::SafeTensorError| Error::invalid(path.display().to_string(), e.to_string());
    let vs = [voxel_size];
    let parts: [(&str, Vec<usize>, &[u8]); 3] = [
        (
            "tsdf",
            dims.iter().map(|&d| d as usize).collect(),
            bytemuck::cast_slice(volume),
        ),
        ("origin", vec![3], bytemuck::cast_slice(&origin)),
        ("voxel_size", vec![1], bytemuck::cast_slice(&vs)),
    ];
    let views = parts
        .iter()
        .map(|(name, shape, data)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)
                .map(|v| (*name, v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(st)?;
    let meta = HashMap::from([
        ("format".to_string(), "cvrecon-tsdf/1".to_string()),
        (
            "layout".to_string(),
            "tsdf[x, y, z]; NaN = no voxel; world = origin + voxel_size * index".to_string(),
        ),
    ]);
    let bytes = safetensors::serialize(views, Some(meta)).map_err(st)?;
    write_atomic(path, |w| w.write_all(&bytes))
}

//! glTF 2.0 binary (`.glb`) output and a reader for what it writes.
//!
//! One mesh, one triangle primitive: `POSITION` (f32 VEC3 with min/max),
//! `NORMAL` (f32 VEC3, unit length: area-weighted [`vertex_normals`], a
//! vertex without faces gets +z since the spec requires unit normals),
//! optional `COLOR_0` (normalised u8 VEC3 at a 4-byte stride, as vertex
//! attributes must be 4-byte aligned) and u32 indices. The JSON chunk is
//! built with `gltf-json`; the file is written atomically
//! ([`super::ply::write_atomic`]).

use super::ply::{vertex_normals, write_atomic};
use super::Mesh;
use crate::error::{Error, Result};
use gltf_json as json;
use json::validation::{Checked::Valid, USize64};
use std::io::Write;
use std::path::Path;

const MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::invalid(path.display().to_string(), reason)
}

fn view(
    root: &mut json::Root,
    offset: usize,
    len: usize,
    stride: Option<usize>,
    target: json::buffer::Target,
) -> json::Index<json::buffer::View> {
    root.push(json::buffer::View {
        buffer: json::Index::new(0),
        byte_length: USize64::from(len),
        byte_offset: Some(USize64::from(offset)),
        byte_stride: stride.map(json::buffer::Stride),
        target: Some(Valid(target)),
        extensions: None,
        extras: Default::default(),
    })
}

#[allow(clippy::too_many_arguments)]
fn accessor(
    root: &mut json::Root,
    view: json::Index<json::buffer::View>,
    count: usize,
    component: json::accessor::ComponentType,
    type_: json::accessor::Type,
    normalized: bool,
    bounds: Option<([f32; 3], [f32; 3])>,
) -> json::Index<json::Accessor> {
    root.push(json::Accessor {
        buffer_view: Some(view),
        byte_offset: Some(USize64(0)),
        count: USize64::from(count),
        component_type: Valid(json::accessor::GenericComponentType(component)),
        extensions: None,
        extras: Default::default(),
        type_: Valid(type_),
        min: bounds.map(|b| json::Value::from(b.0.to_vec())),
        max: bounds.map(|b| json::Value::from(b.1.to_vec())),
        normalized,
        sparse: None,
    })
}

fn pad4(v: &mut Vec<u8>, byte: u8) {
    while v.len() % 4 != 0 {
        v.push(byte);
    }
}

/// Writes `mesh` (with optional per-vertex colours) as a `.glb`.
pub fn write_glb(path: impl AsRef<Path>, mesh: &Mesh, colors: Option<&[[u8; 3]]>) -> Result<()> {
    let path = path.as_ref();
    let nv = mesh.vertices.len();
    if nv == 0 || mesh.faces.is_empty() {
        return Err(bad(path, "an empty mesh has no glTF primitive"));
    }
    if let Some(f) = mesh
        .faces
        .iter()
        .find(|f| f.iter().any(|&i| i as usize >= nv))
    {
        return Err(bad(
            path,
            format!("face {f:?} indexes past the {nv} vertices"),
        ));
    }
    if mesh.vertices.iter().flatten().any(|v| !v.is_finite()) {
        return Err(bad(path, "a vertex is not finite"));
    }
    if let Some(c) = colors.filter(|c| c.len() != nv) {
        return Err(bad(path, format!("{} colours for {nv} vertices", c.len())));
    }
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for v in &mesh.vertices {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
        }
    }
    let normals: Vec<[f32; 3]> = vertex_normals(mesh)
        .into_iter()
        .map(|n| if n == [0.0; 3] { [0.0, 0.0, 1.0] } else { n })
        .collect();
    let mut bin: Vec<u8> = Vec::new();
    let mut root = json::Root {
        asset: json::Asset {
            generator: Some(format!("cvrecon {}", env!("CARGO_PKG_VERSION"))),
            version: "2.0".into(),
            copyright: None,
            extensions: None,
            extras: Default::default(),
            min_version: None,
        },
        ..Default::default()
    };
    use json::accessor::{ComponentType as C, Type as T};
    use json::buffer::Target;
    let off = bin.len();
    bin.extend_from_slice(bytemuck::cast_slice(&mesh.vertices));
    let v = view(&mut root, off, bin.len() - off, None, Target::ArrayBuffer);
    let pos = accessor(&mut root, v, nv, C::F32, T::Vec3, false, Some((lo, hi)));
    let off = bin.len();
    bin.extend_from_slice(bytemuck::cast_slice(&normals));
    let v = view(&mut root, off, bin.len() - off, None, Target::ArrayBuffer);
    let nrm = accessor(&mut root, v, nv, C::F32, T::Vec3, false, None);
    let mut attributes = std::collections::BTreeMap::new();
    attributes.insert(Valid(json::mesh::Semantic::Positions), pos);
    attributes.insert(Valid(json::mesh::Semantic::Normals), nrm);
    if let Some(c) = colors {
        let off = bin.len();
        for rgb in c {
            bin.extend_from_slice(&[rgb[0], rgb[1], rgb[2], 0]);
        }
        let v = view(
            &mut root,
            off,
            bin.len() - off,
            Some(4),
            Target::ArrayBuffer,
        );
        let col = accessor(&mut root, v, nv, C::U8, T::Vec3, true, None);
        attributes.insert(Valid(json::mesh::Semantic::Colors(0)), col);
    }
    let off = bin.len();
    bin.extend_from_slice(bytemuck::cast_slice(&mesh.faces));
    let v = view(
        &mut root,
        off,
        bin.len() - off,
        None,
        Target::ElementArrayBuffer,
    );
    let idx = accessor(
        &mut root,
        v,
        3 * mesh.faces.len(),
        C::U32,
        T::Scalar,
        false,
        None,
    );
    pad4(&mut bin, 0);
    root.push(json::Buffer {
        byte_length: USize64::from(bin.len()),
        uri: None,
        extensions: None,
        extras: Default::default(),
    });
    let m = root.push(json::Mesh {
        extensions: None,
        extras: Default::default(),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: Default::default(),
            indices: Some(idx),
            material: None,
            mode: Valid(json::mesh::Mode::Triangles),
            targets: None,
        }],
        weights: None,
    });
    let node = root.push(json::Node {
        mesh: Some(m),
        ..Default::default()
    });
    let scene = root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        nodes: vec![node],
    });
    root.scene = Some(scene);
    let mut text = root
        .to_vec()
        .map_err(|e| bad(path, format!("glTF JSON: {e}")))?;
    pad4(&mut text, b' ');
    let total = 12 + 8 + text.len() + 8 + bin.len();
    let total = u32::try_from(total)
        .map_err(|_| bad(path, format!("{total} bytes exceed a .glb's 4 GiB")))?;
    write_atomic(path, |w| {
        for word in [MAGIC, 2, total, text.len() as u32, CHUNK_JSON] {
            w.write_all(&word.to_le_bytes())?;
        }
        w.write_all(&text)?;
        for word in [bin.len() as u32, CHUNK_BIN] {
            w.write_all(&word.to_le_bytes())?;
        }
        w.write_all(&bin)
    })
}

/// What [`read_glb`] returns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GlbMesh {
    pub mesh: Mesh,
    pub normals: Vec<[f32; 3]>,
    pub colors: Option<Vec<[u8; 3]>>,
    /// POSITION's min and max as the file states them.
    pub bounds: ([f32; 3], [f32; 3]),
}

/// Reads back a `.glb` of the layout [`write_glb`] writes (one primitive,
/// tightly packed f32 positions and normals, u8 colours at stride 4, u32
/// indices).
pub fn read_glb(path: impl AsRef<Path>) -> Result<GlbMesh> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })?;
    let word = |o: usize| -> Result<u32> {
        bytes
            .get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| bad(path, "truncated"))
    };
    if word(0)? != MAGIC || word(4)? != 2 || word(8)? as usize != bytes.len() {
        return Err(bad(path, "not a glTF 2.0 binary of its stated length"));
    }
    let jlen = word(12)? as usize;
    if word(16)? != CHUNK_JSON || 20 + jlen + 8 > bytes.len() {
        return Err(bad(path, "bad JSON chunk"));
    }
    let root =
        json::Root::from_slice(&bytes[20..20 + jlen]).map_err(|e| bad(path, e.to_string()))?;
    let b0 = 20 + jlen;
    let blen = word(b0)? as usize;
    if word(b0 + 4)? != CHUNK_BIN || b0 + 8 + blen > bytes.len() {
        return Err(bad(path, "bad BIN chunk"));
    }
    let bin = &bytes[b0 + 8..b0 + 8 + blen];
    let prim = root
        .meshes
        .first()
        .and_then(|m| m.primitives.first())
        .ok_or_else(|| bad(path, "no mesh primitive"))?;
    let data =
        |a: json::Index<json::Accessor>, elem: usize| -> Result<(Vec<u8>, &json::Accessor)> {
            let acc = root
                .accessors
                .get(a.value())
                .ok_or_else(|| bad(path, "bad accessor index"))?;
            let v = acc
                .buffer_view
                .and_then(|v| root.buffer_views.get(v.value()))
                .ok_or_else(|| bad(path, "accessor without buffer view"))?;
            let stride = v.byte_stride.map_or(elem, |s| s.0);
            let start = v.byte_offset.map_or(0, |o| o.0 as usize)
                + acc.byte_offset.map_or(0, |o| o.0 as usize);
            let n = acc.count.0 as usize;
            let mut out = Vec::with_capacity(n * elem);
            for i in 0..n {
                let o = start + i * stride;
                out.extend_from_slice(
                    bin.get(o..o + elem)
                        .ok_or_else(|| bad(path, "accessor past the buffer"))?,
                );
            }
            Ok((out, acc))
        };
    let get = |s: json::mesh::Semantic| prim.attributes.get(&Valid(s)).copied();
    let pos = get(json::mesh::Semantic::Positions).ok_or_else(|| bad(path, "no POSITION"))?;
    let (pb, pacc) = data(pos, 12)?;
    let vec3 = |v: &Option<json::Value>| -> [f32; 3] {
        let a = v.as_ref().and_then(|v| v.as_array());
        std::array::from_fn(|k| {
            a.and_then(|a| a.get(k))
                .and_then(|x| x.as_f64())
                .unwrap_or(f64::NAN) as f32
        })
    };
    let mut out = GlbMesh {
        bounds: (vec3(&pacc.min), vec3(&pacc.max)),
        ..Default::default()
    };
    out.mesh.vertices = bytemuck::pod_collect_to_vec(&pb);
    if let Some(n) = get(json::mesh::Semantic::Normals) {
        out.normals = bytemuck::pod_collect_to_vec(&data(n, 12)?.0);
    }
    if let Some(c) = get(json::mesh::Semantic::Colors(0)) {
        out.colors = Some(
            data(c, 3)?
                .0
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        );
    }
    let idx = prim.indices.ok_or_else(|| bad(path, "no indices"))?;
    let ib: Vec<u32> = bytemuck::pod_collect_to_vec(&data(idx, 4)?.0);
    out.mesh.faces = ib.chunks_exact(3).map(|f| [f[0], f[1], f[2]]).collect();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    type R = std::result::Result<(), Box<dyn std::error::Error>>;

    #[test]
    fn glb_round_trip_counts_bounds_colours() -> R {
        let dir = tempfile::tempdir()?;
        let m = crate::eval::shapes::sphere(0.7, 12);
        let colors: Vec<[u8; 3]> = (0..m.vertices.len()).map(|i| [i as u8, 7, 200]).collect();
        let p = dir.path().join("s.glb");
        write_glb(&p, &m, Some(&colors))?;
        let back = read_glb(&p)?;
        assert_eq!(back.mesh, m);
        assert_eq!(back.colors.as_deref(), Some(colors.as_slice()));
        assert_eq!(back.normals.len(), m.vertices.len());
        for k in 0..3 {
            assert!((back.bounds.0[k] + 0.7).abs() < 1e-6 && (back.bounds.1[k] - 0.7).abs() < 1e-6);
        }
        assert!(back
            .normals
            .iter()
            .all(|n| ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) - 1.0).abs() < 1e-5));
        let empty = Mesh::default();
        assert!(write_glb(dir.path().join("e.glb"), &empty, None).is_err());
        assert!(!dir.path().join("e.glb").exists());
        Ok(())
    }
}

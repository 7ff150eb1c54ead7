//! The C API of cvrecon: live reconstruction sessions behind opaque handles
//! (docs/design.md "Sessions and the C API"; the C declarations and their
//! documentation are in `include/cvrecon.h`).
//!
//! Every entry point checks its pointers, runs inside
//! [`std::panic::catch_unwind`] (no panic crosses into C; a session that
//! panicked is poisoned and refuses further work), changes nothing when it
//! fails, and leaves a message for [`cvr_last_error`] on the calling thread.

#![allow(non_camel_case_types)]

use cvrecon_engine::fragment::FragmentOptions;
use cvrecon_engine::mesh::write_ply;
use cvrecon_engine::model::{HostModel, StorageDtype};
use cvrecon_engine::session::{Reconstructor, SessionOptions};
use cvrecon_engine::vk::{Context, ContextOptions, DeviceSelector, StorageMode, ValidationLog};
use cvrecon_engine::Error;
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::Arc;

/// Status codes (`cvr_status` in the header).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum cvr_status {
    CVR_OK = 0,
    CVR_INVALID_ARGUMENT = 1,
    CVR_BAD_FRAME = 2,
    CVR_DEVICE = 3,
    CVR_MODEL = 4,
    CVR_OUT_OF_MEMORY = 5,
    CVR_INTERNAL = 6,
}
use cvr_status::*;

/// Storage precision of device tensors (`cvr_storage`).
pub const CVR_STORAGE_FP16: c_int = 0;
pub const CVR_STORAGE_FP32: c_int = 1;

/// Session options (`cvr_options` in the header).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct cvr_options {
    /// Model: a `.ckpt`/`.pth`/safetensors checkpoint or a converted `.cvrm`;
    /// NULL for the embedded seeded, untrained model (tests only).
    pub model_path: *const c_char,
    /// `CVR_STORAGE_FP16` or `CVR_STORAGE_FP32`.
    pub storage: c_int,
    /// Vulkan device index (`cvrecon devices`), or -1 for the best one.
    pub device_index: c_int,
    /// Reconstruct only the first N coarse tiles; 0 for all.
    pub max_tiles: u32,
    /// Device-memory budget of the session in bytes (frames and flushes);
    /// 0: the default (`DEFAULT_STREAM_BUDGET` streaming, none for a whole run).
    pub max_device_bytes: u64,
    /// Non-zero: the Vulkan validation layer (with synchronization
    /// validation) on; see `cvr_validation_messages`.
    pub validation: c_int,
    /// Streaming: a fragment every N keyframes (0: one whole run at flush).
    pub fragment_every: u32,
    /// Streaming: keyframes per fragment (0: `fragment_every`, at least 2).
    pub fragment_window: u32,
}

/// Session counters (`cvr_stats`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct cvr_stats {
    pub frames: u64,
    pub keyframes: u64,
    /// Frames whose colour is held in memory, and its bytes.
    pub held_frames: u64,
    pub held_bytes: u64,
    pub truncated_walks: u64,
    pub peak_device_bytes: u64,
    /// Wall time of the last flush, ms (0 before one).
    pub flush_ms: f64,
    /// Streaming: matching-encoder submissions, fragments run, voxels of
    /// the global TSDF and its device bytes.
    pub encoded_frames: u64,
    pub fragments: u64,
    pub global_voxels: u64,
    pub global_bytes: u64,
}

/// An opaque session handle (`cvr_session`).
pub struct cvr_session {
    inner: Reconstructor,
    log: Arc<ValidationLog>,
    poisoned: bool,
}

/// A failed call: its status and message.
struct Failure(cvr_status, String);

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        Failure(status_of(&e), e.to_string())
    }
}

fn invalid(msg: impl Into<String>) -> Failure {
    Failure(CVR_INVALID_ARGUMENT, msg.into())
}

/// The status of an engine error.
pub fn status_of(e: &Error) -> cvr_status {
    match e {
        Error::BadFrame { .. } => CVR_BAD_FRAME,
        Error::Loader { .. }
        | Error::Vk { .. }
        | Error::DeviceLost { .. }
        | Error::Timeout { .. }
        | Error::NoDevice { .. }
        | Error::DeviceNotFound { .. }
        | Error::MissingFeature { .. }
        | Error::DeviceLimit { .. }
        | Error::NoComputeQueue { .. }
        | Error::NoValidationLayer { .. }
        | Error::Shader { .. }
        | Error::InterfaceMismatch { .. } => CVR_DEVICE,
        Error::OutOfMemory { .. } | Error::Alloc { .. } | Error::Budget { .. } => CVR_OUT_OF_MEMORY,
        Error::Model(_) => CVR_MODEL,
        Error::Invalid { .. } | Error::Io { .. } | Error::Scene(_) => CVR_INVALID_ARGUMENT,
        Error::Tensor { .. } | Error::Graph { .. } => CVR_INTERNAL,
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|l| *l.borrow_mut() = c);
}

/// Runs `f` with panics caught; a failure's message becomes the thread's
/// last error.
fn guard(f: impl FnOnce() -> Result<(), Failure>) -> cvr_status {
    let r = catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let what = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(Failure(
            CVR_INTERNAL,
            format!("internal error (panic): {what}"),
        ))
    });
    match r {
        Ok(()) => CVR_OK,
        Err(Failure(s, msg)) => {
            set_last_error(&msg);
            s
        }
    }
}

/// [`guard`] for a call on a session: null and poisoned handles are
/// refused, and a panic poisons the session.
fn with_session(
    s: *mut cvr_session,
    f: impl FnOnce(&mut cvr_session) -> Result<(), Failure>,
) -> cvr_status {
    // SAFETY: a non-null `s` comes from `cvr_session_create` and has not been
    // destroyed (the header's contract); the caller does not use it from
    // another thread at the same time.
    let Some(session) = (unsafe { s.as_mut() }) else {
        set_last_error("session is NULL");
        return CVR_INVALID_ARGUMENT;
    };
    if session.poisoned {
        set_last_error("the session failed internally earlier; destroy it");
        return CVR_INTERNAL;
    }
    guard(|| {
        catch_unwind(AssertUnwindSafe(|| f(session))).unwrap_or_else(|p| {
            session.poisoned = true;
            std::panic::resume_unwind(p)
        })
    })
}

/// Reads an optional C string argument.
fn c_str<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>, Failure> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-null, and the caller passes a NUL-terminated string that
    // outlives the call (the header's contract).
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map(Some)
        .map_err(|_| invalid(format!("{what} is not valid UTF-8")))
}

fn load_model(path: Option<&str>) -> Result<HostModel, Failure> {
    let model = match path {
        None => cvrecon_demo::seeded_model(cvrecon_demo::DEFAULT_MODEL_SEED, StorageDtype::F32)
            .map_err(|e| e.to_string()),
        Some(p) => cvrecon_tools::load_model(Path::new(p)).map_err(|e| format!("{p}: {e}")),
    };
    model.map_err(|m| Failure(CVR_MODEL, format!("model: {m}")))
}

fn create(o: &cvr_options) -> Result<Box<cvr_session>, Failure> {
    let storage = match o.storage {
        CVR_STORAGE_FP16 => StorageMode::F16,
        CVR_STORAGE_FP32 => StorageMode::F32,
        s => {
            return Err(invalid(format!(
                "options.storage = {s}: expected 0 (FP16) or 1 (FP32)"
            )))
        }
    };
    let device = match o.device_index {
        -1 => None,
        i if i >= 0 => Some(DeviceSelector::Index(i as usize)),
        i => {
            return Err(invalid(format!(
                "options.device_index = {i}: expected -1 or an index"
            )))
        }
    };
    let model = load_model(c_str(o.model_path, "options.model_path")?)?;
    let mut co = ContextOptions::from_env();
    co.storage = storage;
    if device.is_some() {
        co.device = device;
    }
    if o.validation != 0 {
        co.validation = true;
        co.sync_validation = true;
    }
    let ctx = Context::new(&co)?;
    let log = ctx.validation_log();
    let opts = SessionOptions {
        max_tiles: (o.max_tiles > 0).then_some(o.max_tiles as usize),
        max_device_bytes: (o.max_device_bytes > 0).then_some(o.max_device_bytes),
        fragments: (o.fragment_every > 0).then(|| {
            let window = (o.fragment_window > 0).then_some(o.fragment_window as usize);
            FragmentOptions::new(o.fragment_every as usize, window)
        }),
        ..Default::default()
    };
    let inner = Reconstructor::new(ctx, Arc::new(model), opts)?;
    Ok(Box::new(cvr_session {
        inner,
        log,
        poisoned: false,
    }))
}

/// Creates a session; NULL on failure (`*out` says why when `out` is not NULL).
///
/// # Safety
/// `options` is NULL or points to a valid `cvr_options`; `out` is NULL or
/// writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_session_create(
    options: *const cvr_options,
    out: *mut cvr_status,
) -> *mut cvr_session {
    let mut session = std::ptr::null_mut();
    let status = guard(|| {
        // SAFETY: NULL or a valid `cvr_options` (this function's contract).
        let o = unsafe { options.as_ref() }.ok_or_else(|| invalid("options is NULL"))?;
        session = Box::into_raw(create(o)?);
        Ok(())
    });
    // SAFETY: NULL or writable (this function's contract).
    if let Some(out) = unsafe { out.as_mut() } {
        *out = status;
    }
    session
}

/// Destroys a session (NULL is ignored).
///
/// # Safety
/// `s` is NULL or a live handle from `cvr_session_create`, not used again.
#[no_mangle]
pub unsafe extern "C" fn cvr_session_destroy(s: *mut cvr_session) {
    // SAFETY: NULL or a live handle handed back once (this function's contract).
    unsafe { destroy(s) }
}

/// Frees a handle made by `Box::into_raw` (NULL is ignored), with panics
/// caught.
///
/// # Safety
/// `p` is NULL or a live handle from `Box::into_raw`, not used afterwards.
unsafe fn destroy<T>(p: *mut T) {
    if p.is_null() {
        return;
    }
    let _ = guard(|| {
        // SAFETY: a live handle from `Box::into_raw`, handed back exactly
        // once (this function's contract).
        drop(unsafe { Box::from_raw(p) });
        Ok(())
    });
}

/// Adds a frame (see the header for the layouts).
///
/// # Safety
/// `rgb` points to `w * h * 3` readable bytes, `pose` to 16 and `k` to 9
/// floats; `is_keyframe` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_add_frame(
    s: *mut cvr_session,
    rgb: *const u8,
    w: u32,
    h: u32,
    pose: *const f32,
    k: *const f32,
    is_keyframe: *mut c_int,
) -> cvr_status {
    with_session(s, |session| {
        let null = [
            (rgb.is_null(), "rgb"),
            (pose.is_null(), "pose"),
            (k.is_null(), "K"),
        ];
        if let Some((_, name)) = null.iter().find(|(n, _)| *n) {
            return Err(invalid(format!("{name} is NULL")));
        }
        if w == 0 || h == 0 {
            return Err(invalid(format!(
                "image size {w}x{h}: width and height must be positive"
            )));
        }
        let len = (w as usize)
            .checked_mul(h as usize)
            .and_then(|n| n.checked_mul(3))
            .filter(|&n| n <= isize::MAX as usize)
            .ok_or_else(|| invalid(format!("image size {w}x{h} is too large")))?;
        // SAFETY: non-null, and `len`, `16`, `9` elements are readable (this
        // function's contract); the slices live for this call only.
        let (rgb, pose, k) = unsafe {
            (
                std::slice::from_raw_parts(rgb, len),
                std::slice::from_raw_parts(pose, 16),
                std::slice::from_raw_parts(k, 9),
            )
        };
        let pose: [[f32; 4]; 4] = std::array::from_fn(|r| std::array::from_fn(|c| pose[4 * r + c]));
        let k: [[f32; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| k[3 * r + c]));
        let ev = session.inner.add_frame(rgb, w, h, pose, k)?;
        // SAFETY: NULL or writable (this function's contract).
        if let Some(out) = unsafe { is_keyframe.as_mut() } {
            *out = c_int::from(ev.keyframe);
        }
        Ok(())
    })
}

/// Runs the reconstruction on the keyframes so far.
///
/// # Safety
/// `s` is NULL or a live handle.
#[no_mangle]
pub unsafe extern "C" fn cvr_flush(s: *mut cvr_session) -> cvr_status {
    with_session(s, |session| {
        session.inner.flush()?;
        Ok(())
    })
}

/// The last flush's mesh: `3 * n_vertices` floats (x, y, z in metres, world
/// frame) and `3 * n_faces` vertex indices, valid until the next call on
/// the session.
///
/// # Safety
/// `s` is NULL or a live handle; the out pointers are NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_mesh(
    s: *mut cvr_session,
    vertices: *mut *const f32,
    n_vertices: *mut u32,
    faces: *mut *const u32,
    n_faces: *mut u32,
) -> cvr_status {
    with_session(s, |session| {
        if vertices.is_null() || n_vertices.is_null() || faces.is_null() || n_faces.is_null() {
            return Err(invalid("an output pointer of cvr_mesh is NULL"));
        }
        let mesh = session
            .inner
            .mesh()
            .ok_or_else(|| invalid("the session has no mesh yet: call cvr_flush first"))?;
        let nv = u32::try_from(mesh.vertices.len())
            .map_err(|_| invalid("the mesh has more than 2^32 vertices"))?;
        let nf = u32::try_from(mesh.faces.len())
            .map_err(|_| invalid("the mesh has more than 2^32 faces"))?;
        let v = match nv {
            0 => std::ptr::null(),
            _ => mesh.vertices.as_ptr().cast::<f32>(),
        };
        let f = match nf {
            0 => std::ptr::null(),
            _ => mesh.faces.as_ptr().cast::<u32>(),
        };
        // SAFETY: all four are non-null and writable (checked above and this
        // function's contract); the data they point to lives in the session
        // until its next flush or destruction.
        unsafe {
            *vertices = v;
            *n_vertices = nv;
            *faces = f;
            *n_faces = nf;
        }
        Ok(())
    })
}

/// Writes the last flush's mesh as binary PLY with normals, atomically.
///
/// # Safety
/// `s` is NULL or a live handle; `path` is NULL or a NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn cvr_write_mesh(s: *mut cvr_session, path: *const c_char) -> cvr_status {
    with_session(s, |session| {
        let path = c_str(path, "path")?.ok_or_else(|| invalid("path is NULL"))?;
        if path.is_empty() {
            return Err(invalid("path is empty"));
        }
        let mesh = session
            .inner
            .mesh()
            .ok_or_else(|| invalid("the session has no mesh yet: call cvr_flush first"))?;
        write_ply(path, mesh, true)?;
        Ok(())
    })
}

/// The session's counters.
///
/// # Safety
/// `s` is NULL or a live handle; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_get_stats(s: *mut cvr_session, out: *mut cvr_stats) -> cvr_status {
    with_session(s, |session| {
        // SAFETY: NULL or writable (this function's contract).
        let out = unsafe { out.as_mut() }.ok_or_else(|| invalid("out is NULL"))?;
        let st = session.inner.stats();
        *out = cvr_stats {
            frames: st.frames as u64,
            keyframes: st.keyframes as u64,
            held_frames: st.held_frames as u64,
            held_bytes: st.held_bytes,
            truncated_walks: st.truncated_walks as u64,
            peak_device_bytes: st.peak_device_bytes,
            flush_ms: st
                .stage_ms
                .iter()
                .find(|(n, _)| n == "flush")
                .map_or(0.0, |(_, ms)| *ms),
            encoded_frames: st.encoded_frames as u64,
            fragments: session.inner.fragments().len() as u64,
            global_voxels: st.global_voxels as u64,
            global_bytes: st.global_bytes,
        };
        Ok(())
    })
}

/// An opaque scene reader (`cvr_scene`): a recorded scene's frames for
/// examples and tests (apps pass their camera's frames directly).
pub struct cvr_scene {
    inner: cvrecon_engine::scene::Scene,
}

/// Opens a scene: a `scene.json` or its folder, a ScanNet export or an
/// ios_logger capture (the CLI's formats); NULL on failure (`*out` says
/// why when `out` is not NULL).
///
/// # Safety
/// `path` is NULL or a NUL-terminated string; `out` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_scene_open(
    path: *const c_char,
    out: *mut cvr_status,
) -> *mut cvr_scene {
    let mut scene = std::ptr::null_mut();
    let status = guard(|| {
        let p = c_str(path, "path")?.ok_or_else(|| invalid("path is NULL"))?;
        let mut p = std::path::PathBuf::from(p);
        if p.is_dir() {
            p = p.join("scene.json");
        }
        let opts = cvrecon_engine::scene::LoadOptions::default();
        let inner = cvrecon_engine::scene::Scene::load(&p, &opts).map_err(Error::from)?;
        scene = Box::into_raw(Box::new(cvr_scene { inner }));
        Ok(())
    });
    // SAFETY: NULL or writable (this function's contract).
    if let Some(out) = unsafe { out.as_mut() } {
        *out = status;
    }
    scene
}

/// Frames, image size and intrinsics (row-major K, 9 floats) of a scene.
///
/// # Safety
/// `s` is NULL or a live scene; each output is NULL or writable (`k`: 9
/// floats).
#[no_mangle]
pub unsafe extern "C" fn cvr_scene_info(
    s: *const cvr_scene,
    frames: *mut u32,
    width: *mut u32,
    height: *mut u32,
    k: *mut f32,
) -> cvr_status {
    guard(|| {
        // SAFETY: NULL or a live scene (this function's contract).
        let s = unsafe { s.as_ref() }.ok_or_else(|| invalid("scene is NULL"))?;
        let sc = &s.inner;
        // SAFETY: each is NULL or writable (this function's contract).
        unsafe {
            if let Some(o) = frames.as_mut() {
                *o = sc.len() as u32;
            }
            if let Some(o) = width.as_mut() {
                *o = sc.width;
            }
            if let Some(o) = height.as_mut() {
                *o = sc.height;
            }
            if !k.is_null() {
                let kk = std::slice::from_raw_parts_mut(k, 9);
                for (i, v) in kk.iter_mut().enumerate() {
                    *v = sc.intrinsics[i / 3][i % 3];
                }
            }
        }
        Ok(())
    })
}

/// Frame `index` of a scene: its colour (RGB8, `width * height * 3` bytes
/// into `rgb`, which holds `rgb_bytes`) and camera-to-world pose
/// (row-major, 16 floats). Nothing is written when it fails.
///
/// # Safety
/// `s` is NULL or a live scene; `rgb` is NULL or `rgb_bytes` writable bytes;
/// `pose` is NULL or 16 writable floats.
#[no_mangle]
pub unsafe extern "C" fn cvr_scene_frame(
    s: *const cvr_scene,
    index: u32,
    rgb: *mut u8,
    rgb_bytes: usize,
    pose: *mut f32,
) -> cvr_status {
    guard(|| {
        // SAFETY: NULL or a live scene (this function's contract).
        let s = unsafe { s.as_ref() }.ok_or_else(|| invalid("scene is NULL"))?;
        if rgb.is_null() || pose.is_null() {
            return Err(invalid(if rgb.is_null() {
                "rgb is NULL"
            } else {
                "pose is NULL"
            }));
        }
        let sc = &s.inner;
        let i = index as usize;
        if i >= sc.len() {
            return Err(invalid(format!(
                "frame {index}: the scene has {} frames",
                sc.len()
            )));
        }
        let img = sc.load_rgb(i).map_err(Error::from)?;
        if img.len() > rgb_bytes {
            return Err(invalid(format!(
                "rgb_bytes = {rgb_bytes}: frame {index} needs {} ({}x{} RGB8)",
                img.len(),
                sc.width,
                sc.height
            )));
        }
        let p = sc.frames[i].pose;
        // SAFETY: `rgb` holds `rgb_bytes` >= img.len() writable bytes and
        // `pose` 16 floats (this function's contract).
        unsafe {
            std::ptr::copy_nonoverlapping(img.as_ptr(), rgb, img.len());
            let out = std::slice::from_raw_parts_mut(pose, 16);
            for (j, v) in out.iter_mut().enumerate() {
                *v = p[j / 4][j % 4] as f32;
            }
        }
        Ok(())
    })
}

/// Destroys a scene (NULL is ignored).
///
/// # Safety
/// `s` is NULL or a live scene, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn cvr_scene_destroy(s: *mut cvr_scene) {
    // SAFETY: NULL or a live scene handed back once (this function's contract).
    unsafe { destroy(s) }
}

/// Validation-layer messages collected so far (0 unless the session was
/// created with `validation`); each is also on the thread's last error.
///
/// # Safety
/// `s` is NULL or a live handle; `count` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn cvr_validation_messages(
    s: *mut cvr_session,
    count: *mut u32,
) -> cvr_status {
    with_session(s, |session| {
        // SAFETY: NULL or writable (this function's contract).
        let count = unsafe { count.as_mut() }.ok_or_else(|| invalid("count is NULL"))?;
        let msgs = session.log.snapshot();
        *count = u32::try_from(msgs.len()).unwrap_or(u32::MAX);
        if let Some(last) = msgs.last() {
            set_last_error(last);
        }
        Ok(())
    })
}

/// The message of the last failed call on this thread ("" if none); valid
/// until the next failed call on this thread.
#[no_mangle]
pub extern "C" fn cvr_last_error() -> *const c_char {
    LAST_ERROR.with(|l| l.borrow().as_ptr())
}

/// The library version, e.g. "0.1.0".
#[no_mangle]
pub extern "C" fn cvr_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The device the session runs on, for Rust callers (tests).
pub fn session_device_name(s: &cvr_session) -> String {
    s.inner.context().info().name.clone()
}

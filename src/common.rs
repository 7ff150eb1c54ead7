//! Shared CLI plumbing: model and scene loading.

use cvrecon_engine::model::{HostModel, StorageDtype};
use cvrecon_engine::scene::{LoadOptions, Scene};
use cvrecon_engine::{Error, Result};
use std::path::{Path, PathBuf};

/// Scene and model arguments shared by the subcommands.
#[derive(clap::Args, Debug, Clone)]
pub struct SceneArgs {
    /// Scene: a scene.json (or its folder), a ScanNet export or an ios_logger
    /// capture. Without it, the embedded synthetic demo room.
    pub scene: Option<PathBuf>,
    /// Model: a converted `.cvrm` file or a Lightning `.ckpt` (converted on
    /// the fly). Without it, the embedded seeded (untrained) reduced model.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Without --model: the embedded seeded model with D depth planes and C
    /// cost-volume channels, as DxC (32x1 is the reduced default, 64x7 the
    /// released configuration).
    #[arg(long, value_parser = parse_dxc, conflicts_with = "model")]
    pub seeded: Option<(usize, usize)>,
    /// Resize every frame to WxH (multiples of 32), scaling the intrinsics.
    #[arg(long, value_parser = parse_size)]
    pub resize: Option<(u32, u32)>,
}

fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected WxH, e.g. 640x480"))?;
    let w = w.parse().map_err(|_| format!("`{s}`: bad width"))?;
    let h = h.parse().map_err(|_| format!("`{s}`: bad height"))?;
    Ok((w, h))
}

fn parse_dxc(s: &str) -> std::result::Result<(usize, usize), String> {
    let (d, c) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}`: expected DxC, e.g. 64x7"))?;
    let d: usize = d
        .parse()
        .map_err(|_| format!("`{s}`: bad depth-plane count"))?;
    let c: usize = c.parse().map_err(|_| format!("`{s}`: bad channel count"))?;
    if d == 0 || c == 0 {
        return Err(format!("`{s}`: D and C must be positive"));
    }
    Ok((d, c))
}

/// Loads the model of the arguments (see [`load_model`]).
pub fn load_model_of(args: &SceneArgs) -> Result<HostModel> {
    match (args.model.as_deref(), args.seeded) {
        (None, Some((d, c))) => Ok(cvrecon_demo::seeded_model_dxc(
            cvrecon_demo::DEFAULT_MODEL_SEED,
            StorageDtype::F32,
            d,
            c,
        )?),
        (path, _) => load_model(path),
    }
}

/// Loads a model file, converting a checkpoint in memory if needed.
pub fn load_model(path: Option<&Path>) -> Result<HostModel> {
    let Some(path) = path else {
        return Ok(cvrecon_demo::seeded_model(
            cvrecon_demo::DEFAULT_MODEL_SEED,
            StorageDtype::F32,
        )?);
    };
    cvrecon_tools::load_model(path).map_err(|e| match e {
        cvrecon_tools::ConvertError::Io { path, source } => Error::Io {
            path: path.display().to_string(),
            source,
        },
        cvrecon_tools::ConvertError::Model(m) => Error::Model(m),
        e => Error::invalid(path.display().to_string(), e.to_string()),
    })
}

/// Loads the scene, or renders the embedded demo room into a cache folder.
pub fn load_scene_or_demo(args: &SceneArgs) -> Result<Scene> {
    let opts = LoadOptions {
        resize: args.resize,
        ..Default::default()
    };
    match &args.scene {
        Some(p) => Ok(Scene::load(p, &opts)?),
        None => {
            // Rendered once per version and seed into a cache folder.
            let dir = std::env::temp_dir().join(format!(
                "cvrecon-demo-{}-{}",
                env!("CARGO_PKG_VERSION"),
                cvrecon_demo::DEFAULT_SCENE_SEED
            ));
            let json = dir.join("scene.json");
            if !json.is_file() {
                let demo = cvrecon_demo::render_scene(&Default::default())?;
                cvrecon_demo::write_scene(&dir, &demo)?;
            }
            Ok(Scene::load(&json, &opts)?)
        }
    }
}

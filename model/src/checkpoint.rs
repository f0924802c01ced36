//! Checkpoints in burn's record format (burnpack, `.bpk`), the default checkpoint built into
//! the crate, and the model id derived from checkpoint bytes.

use burn::module::Module;
use burn::prelude::*;
use burn::store::ModuleRecord;

use crate::config::ModelConfig;
use crate::model::LampModel;

/// Why a checkpoint could not be saved or loaded.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The record could not be serialised or parsed, or does not fit the model.
    #[error("checkpoint {origin}: {reason}")]
    Record {
        /// File path, or `<bytes>` / `<default>`.
        origin: String,
        /// What burn said.
        reason: String,
    },
    /// The file could not be read or written.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
}

/// Burnpack bytes of the default lamp-s checkpoint, 256-byte aligned.
#[repr(C, align(256))]
struct Aligned<T: ?Sized>(T);

static DEFAULT_CHECKPOINT: &Aligned<[u8]> = &Aligned(*include_bytes!("../checkpoints/lamp-s.bpk"));

/// The bytes of the default checkpoint built into the crate (a lamp-s, see
/// [`ModelConfig::lamp_s`]).
pub fn default_checkpoint_bytes() -> &'static [u8] {
    &DEFAULT_CHECKPOINT.0
}

static MTR_CHECKPOINT: &Aligned<[u8]> = &Aligned(*include_bytes!("../checkpoints/mtr-s.bpk"));

/// The bytes of the trained MTR-style baseline checkpoint built into the crate (an mtr-s,
/// see [`ModelConfig::mtr_s`]).
pub fn mtr_checkpoint_bytes() -> &'static [u8] {
    &MTR_CHECKPOINT.0
}

static LAMP_SCENE_CHECKPOINT: &Aligned<[u8]> =
    &Aligned(*include_bytes!("../checkpoints/lamp-scene.bpk"));
static MTR_SCENE_CHECKPOINT: &Aligned<[u8]> =
    &Aligned(*include_bytes!("../checkpoints/mtr-scene.bpk"));

/// The trained checkpoint built into the crate for `config`, where it is one of the
/// built-in configs (lamp-s, mtr-s, lamp-scene, mtr-scene; compared whole, so a config
/// that differs in any field has none).
pub fn builtin_checkpoint_bytes(config: &ModelConfig) -> Option<&'static [u8]> {
    if *config == ModelConfig::lamp_s() {
        Some(default_checkpoint_bytes())
    } else if *config == ModelConfig::mtr_s() {
        Some(mtr_checkpoint_bytes())
    } else if *config == ModelConfig::lamp_scene() {
        Some(&LAMP_SCENE_CHECKPOINT.0)
    } else if *config == ModelConfig::mtr_scene() {
        Some(&MTR_SCENE_CHECKPOINT.0)
    } else {
        None
    }
}

/// The model id of a checkpoint: `<config name>@<first 8 hex digits of its FNV-1a hash>`,
/// at most 25 ASCII bytes.
pub fn model_id(config: &ModelConfig, bytes: &[u8]) -> String {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        hash ^= b as u64;
        hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{}@{:08x}", config.name, (hash >> 32) as u32)
}

/// Serialises the model's parameters to burnpack bytes.
pub fn to_bytes(model: LampModel) -> Result<Vec<u8>, CheckpointError> {
    let bytes = model
        .into_record()
        .into_bytes()
        .map_err(|e| CheckpointError::Record {
            origin: "<bytes>".into(),
            reason: e.to_string(),
        })?;
    Ok(bytes.to_vec())
}

/// Builds a model of `config` on `device` and loads burnpack `bytes` into it.
pub fn from_bytes(
    config: &ModelConfig,
    bytes: &[u8],
    device: &Device,
) -> Result<LampModel, CheckpointError> {
    // A copy into an owned buffer: burn reads tensors from it with their alignment.
    let owned = burn::tensor::Bytes::from_bytes_vec(bytes.to_vec());
    let record = ModuleRecord::from_bytes(owned).map_err(|e| CheckpointError::Record {
        origin: "<bytes>".into(),
        reason: e.to_string(),
    })?;
    LampModel::new(config, device)
        .try_load_record(record)
        .map_err(|e| CheckpointError::Record {
            origin: "<bytes>".into(),
            reason: e.to_string(),
        })
}

/// Writes the model's parameters to a `.bpk` file.
pub fn save_file(model: LampModel, path: &std::path::Path) -> Result<(), CheckpointError> {
    let bytes = to_bytes(model)?;
    std::fs::write(path, bytes).map_err(|e| CheckpointError::Io {
        path: path.display().to_string(),
        source: e,
    })
}

/// Reads a `.bpk` file into a model of `config`; also returns the file's bytes (for the id).
pub fn load_file(
    config: &ModelConfig,
    path: &std::path::Path,
    device: &Device,
) -> Result<(LampModel, Vec<u8>), CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| CheckpointError::Io {
        path: path.display().to_string(),
        source: e,
    })?;
    let model = from_bytes(config, &bytes, device).map_err(|e| match e {
        CheckpointError::Record { reason, .. } => CheckpointError::Record {
            origin: path.display().to_string(),
            reason,
        },
        other => other,
    })?;
    Ok((model, bytes))
}

/// The default model: lamp-s with the built-in checkpoint, and its id.
pub fn default_model(device: &Device) -> Result<(LampModel, String), CheckpointError> {
    let config = ModelConfig::lamp_s();
    let bytes = default_checkpoint_bytes();
    let model = from_bytes(&config, bytes, device).map_err(|e| match e {
        CheckpointError::Record { reason, .. } => CheckpointError::Record {
            origin: "<default>".into(),
            reason,
        },
        other => other,
    })?;
    Ok((model, model_id(&config, bytes)))
}

/// A freshly initialised lamp-s with a fixed seed: what the built-in checkpoint holds
/// until a trained one replaces it (`cargo run -p lamp-model --example init_checkpoint`).
pub fn fresh_lamp_s(device: &Device, seed: u64) -> LampModel {
    device.seed(seed);
    LampModel::new(&ModelConfig::lamp_s(), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_checkpoint_loads_and_has_a_short_ascii_id() {
        let device = Device::flex();
        let (model, id) = default_model(&device).expect("the built-in checkpoint loads");
        assert!(
            id.starts_with("lamp-s@") && id.len() <= 31 && id.is_ascii(),
            "{id}"
        );
        assert_eq!(model.config, ModelConfig::lamp_s());
        assert!(default_checkpoint_bytes().len() < 4 << 20);
    }

    #[test]
    fn round_trip_through_bytes_and_files_keeps_parameters() {
        let device = Device::flex();
        let config = ModelConfig::lamp_s();
        let model = LampModel::new(&config, &device);
        let reference = model.encoder[0].attn.query.weight.val().into_data();
        let bytes = to_bytes(model.clone()).unwrap();
        let loaded = from_bytes(&config, &bytes, &device).unwrap();
        assert_eq!(
            loaded.encoder[0].attn.query.weight.val().into_data(),
            reference
        );
        let dir = std::env::temp_dir().join(format!("lamp-model-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.bpk");
        save_file(model, &path).unwrap();
        let (from_file, file_bytes) = load_file(&config, &path, &device).unwrap();
        assert_eq!(
            from_file.encoder[0].attn.query.weight.val().into_data(),
            reference
        );
        assert_eq!(model_id(&config, &file_bytes), model_id(&config, &bytes));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_checkpoint_of_other_sizes_or_garbage_is_refused() {
        let device = Device::flex();
        let bytes = to_bytes(LampModel::new(&ModelConfig::mtr_s(), &device)).unwrap();
        assert!(from_bytes(&ModelConfig::lamp_s(), &bytes, &device).is_err());
        assert!(from_bytes(&ModelConfig::lamp_s(), b"not a burnpack", &device).is_err());
        let err = load_file(
            &ModelConfig::lamp_s(),
            std::path::Path::new("/nonexistent/x.bpk"),
            &device,
        );
        assert!(matches!(err, Err(CheckpointError::Io { .. })));
    }
}

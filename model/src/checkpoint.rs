//! Checkpoints in burn's record format (burnpack, `.bpk`), the default checkpoint built into
//! the crate, and the model id derived from checkpoint bytes.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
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
    /// A float parameter of the record holds NaN or infinite values: a model loaded from it
    /// would answer every scene with non-finite trajectories.
    #[error(
        "checkpoint {origin}: parameter {parameter} holds {count} of {total} values that are NaN or infinite"
    )]
    NonFinite {
        /// File path, or `<bytes>` / `<default>`.
        origin: String,
        /// The parameter's module path (for example `decoder.0.cross_attn.output.weight`).
        parameter: String,
        /// Its values that are not finite.
        count: usize,
        /// All its values.
        total: usize,
    },
    /// Two models to average have different numbers of parameters (another config).
    #[error("averaging checkpoints: the model added has {found} parameters, the mean {expected}")]
    ParameterCount {
        /// Float parameters of the model added.
        found: usize,
        /// Float parameters of the mean.
        expected: usize,
    },
    /// Two models to average have a parameter of different sizes (another config).
    #[error("averaging checkpoints: parameter {index} has {found} values, the mean has {expected}")]
    ParameterSize {
        /// The parameter's position in the model's parameter order.
        index: usize,
        /// Its number of values in the model added.
        found: usize,
        /// Its number of values in the mean.
        expected: usize,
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

impl CheckpointError {
    /// The same error, naming `origin` (a file path, or `<default>`) as where the record
    /// came from.
    fn with_origin(self, origin: &str) -> Self {
        match self {
            CheckpointError::Record { reason, .. } => CheckpointError::Record {
                origin: origin.to_string(),
                reason,
            },
            CheckpointError::NonFinite {
                parameter,
                count,
                total,
                ..
            } => CheckpointError::NonFinite {
                origin: origin.to_string(),
                parameter,
                count,
                total,
            },
            other => other,
        }
    }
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
    let model = LampModel::new(config, device)
        .try_load_record(record)
        .map_err(|e| CheckpointError::Record {
            origin: "<bytes>".into(),
            reason: format!(
                "it does not fit model config `{}`: {}",
                config.name,
                shorten_list(&e.to_string())
            ),
        })?;
    check_finite(&model, "<bytes>")?;
    Ok(model)
}

/// How many items of a list in one of burn's messages are kept (`["a", "b", "c", "d"]`
/// as `a; b; c (and 1 more of 4)`).
const LISTED_ITEMS: usize = 3;

/// burn's message with a list it ends in (`Apply errors: ["a", "b", ...]`, one item per
/// parameter) cut to its first [`LISTED_ITEMS`] items and the count of the rest: a config of
/// another size would otherwise name every parameter of the model, kilobytes on one line.
/// A message of any other form is returned as it is.
fn shorten_list(message: &str) -> String {
    let Some(start) = message.find(": [\"") else {
        return message.to_string();
    };
    let Some(body) = message[start + 3..].strip_suffix(']') else {
        return message.to_string();
    };
    let items: Vec<&str> = body.split("\", \"").collect();
    if items.len() <= LISTED_ITEMS {
        return message.to_string();
    }
    let shown: Vec<&str> = items[..LISTED_ITEMS]
        .iter()
        .map(|item| item.trim_matches('"'))
        .collect();
    format!(
        "{}: {} (and {} more of {})",
        &message[..start],
        shown.join("; "),
        items.len() - LISTED_ITEMS,
        items.len()
    )
}

/// Refuses a model with a float parameter that holds NaN or infinite values, naming the
/// first such parameter by its module path.
fn check_finite(model: &LampModel, origin: &str) -> Result<(), CheckpointError> {
    /// Walks the parameters, keeping the module path and the first non-finite one.
    struct Finite {
        path: Vec<String>,
        first: Option<(String, usize, usize)>,
    }
    impl ModuleVisitor for Finite {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.first.is_some() {
                return;
            }
            let data = param.val().into_data();
            let count = data.iter::<f32>().filter(|v| !v.is_finite()).count();
            if count > 0 {
                self.first = Some((self.path.join("."), count, data.num_elements()));
            }
        }
    }
    let mut finite = Finite {
        path: Vec::new(),
        first: None,
    };
    model.visit(&mut finite);
    match finite.first {
        Some((parameter, count, total)) => Err(CheckpointError::NonFinite {
            origin: origin.to_string(),
            parameter,
            count,
            total,
        }),
        None => Ok(()),
    }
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
    let model = from_bytes(config, &bytes, device)
        .map_err(|e| e.with_origin(&path.display().to_string()))?;
    Ok((model, bytes))
}

/// The default model: lamp-s with the built-in checkpoint, and its id.
pub fn default_model(device: &Device) -> Result<(LampModel, String), CheckpointError> {
    let config = ModelConfig::lamp_s();
    let bytes = default_checkpoint_bytes();
    let model = from_bytes(&config, bytes, device).map_err(|e| e.with_origin("<default>"))?;
    Ok((model, model_id(&config, bytes)))
}

/// The running mean of model parameters (weight averaging over training epochs, as
/// stochastic weight averaging does): `mean` is the mean of `count` models, and the result
/// is the mean of those and `model`, every float parameter
/// `mean + (model - mean) / (count + 1)`. Both must be of the same config (one parameter
/// of another size is refused); `count = 0` gives `model`'s parameters.
pub fn running_mean(
    mean: LampModel,
    model: &LampModel,
    count: usize,
) -> Result<LampModel, CheckpointError> {
    /// Every float parameter of a model, flattened, in the module's parameter order.
    struct Collect(Vec<Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values = param.val();
            let n = values.shape().num_elements();
            self.0.push(values.reshape([n]));
        }
    }
    /// Moves each float parameter of the mean towards the collected one.
    struct Blend {
        added: std::vec::IntoIter<Tensor<1>>,
        weight: f32,
        index: usize,
        mismatch: Option<CheckpointError>,
    }
    impl ModuleMapper for Blend {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let index = self.index;
            self.index += 1;
            // The counts were compared before mapping.
            let Some(added) = self.added.next() else {
                return param;
            };
            let weight = self.weight;
            let (found, expected) = (
                added.shape().num_elements(),
                param.val().shape().num_elements(),
            );
            if found != expected {
                self.mismatch.get_or_insert(CheckpointError::ParameterSize {
                    index,
                    found,
                    expected,
                });
                return param;
            }
            param.map(|mean| {
                let added = added.reshape(mean.dims());
                mean.clone() + (added - mean).mul_scalar(weight)
            })
        }
    }
    /// How many float parameters a model has.
    struct Count(usize);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, _: &Param<Tensor<D>>) {
            self.0 += 1;
        }
    }
    let mut collect = Collect(Vec::new());
    model.visit(&mut collect);
    let mut in_mean = Count(0);
    mean.visit(&mut in_mean);
    if in_mean.0 != collect.0.len() {
        return Err(CheckpointError::ParameterCount {
            found: collect.0.len(),
            expected: in_mean.0,
        });
    }
    let mut blend = Blend {
        added: collect.0.into_iter(),
        weight: 1.0 / (count as f32 + 1.0),
        index: 0,
        mismatch: None,
    };
    let mean = mean.map(&mut blend);
    match blend.mismatch {
        Some(err) => Err(err),
        None => Ok(mean),
    }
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
    fn running_mean_averages_every_parameter_and_refuses_another_config() {
        let device = Device::flex();
        let config = ModelConfig::lamp_s();
        let models: Vec<LampModel> = (0..3).map(|_| LampModel::new(&config, &device)).collect();
        let weight = |m: &LampModel| {
            m.encoder[0]
                .attn
                .query
                .weight
                .val()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        let mut mean = models[0].clone();
        for (count, model) in models.iter().enumerate().skip(1) {
            mean = running_mean(mean, model, count).unwrap();
        }
        let (a, b, c, got) = (
            weight(&models[0]),
            weight(&models[1]),
            weight(&models[2]),
            weight(&mean),
        );
        assert_ne!(a, b);
        for i in 0..a.len() {
            let want = (a[i] + b[i] + c[i]) / 3.0;
            assert!((got[i] - want).abs() < 1e-5, "{i}: {} vs {want}", got[i]);
        }
        // count = 0 is the model itself.
        let first = running_mean(models[1].clone(), &models[2], 0).unwrap();
        assert_eq!(weight(&first), c);
        let other = LampModel::new(&ModelConfig::mtr_s(), &device);
        assert!(matches!(
            running_mean(models[0].clone(), &other, 1),
            Err(CheckpointError::ParameterCount { .. } | CheckpointError::ParameterSize { .. })
        ));
    }

    #[test]
    fn a_checkpoint_with_a_non_finite_weight_is_refused_naming_the_parameter() {
        /// Sets one value of the `target`-th float parameter to `value`.
        struct Poison {
            index: usize,
            target: usize,
            value: f32,
        }
        impl ModuleMapper for Poison {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let index = self.index;
                self.index += 1;
                if index != self.target {
                    return param;
                }
                let value = self.value;
                param.map(|t| {
                    let dims = t.dims();
                    let mut values = t.into_data().try_into_vec::<f32>().unwrap();
                    values[0] = value;
                    Tensor::from_data(TensorData::new(values, dims), &Device::flex())
                })
            }
        }
        let device = Device::flex();
        for value in [f32::NAN, f32::INFINITY] {
            let model = fresh_lamp_s(&device, 3).map(&mut Poison {
                index: 0,
                target: 5,
                value,
            });
            let bytes = to_bytes(model).unwrap();
            match from_bytes(&ModelConfig::lamp_s(), &bytes, &device) {
                Err(CheckpointError::NonFinite {
                    origin,
                    parameter,
                    count,
                    total,
                }) => {
                    assert_eq!(origin, "<bytes>");
                    assert_eq!(count, 1);
                    assert!(total > 1, "{total}");
                    assert!(parameter.contains('.'), "a module path: {parameter}");
                }
                other => panic!("{value}: expected NonFinite, got {:?}", other.err()),
            }
        }
        // The same file through `load_file` names the file.
        let dir = std::env::temp_dir().join(format!("lamp-nonfinite-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("nan.bpk");
        let model = fresh_lamp_s(&device, 3).map(&mut Poison {
            index: 0,
            target: 0,
            value: f32::NAN,
        });
        save_file(model, &path).unwrap();
        let err = load_file(&ModelConfig::lamp_s(), &path, &device)
            .err()
            .unwrap();
        assert!(
            matches!(&err, CheckpointError::NonFinite { origin, .. } if origin.ends_with("nan.bpk")),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_long_list_in_burns_message_is_cut_to_its_first_items() {
        let message = r#"Record validation error: Apply errors: ["a.weight: shape mismatch", "b.bias: shape mismatch", "c: x", "d: y", "e: z"]"#;
        assert_eq!(
            shorten_list(message),
            "Record validation error: Apply errors: a.weight: shape mismatch; b.bias: shape mismatch; c: x (and 2 more of 5)"
        );
        let short = r#"Missing tensors: ["a", "b"]"#;
        assert_eq!(shorten_list(short), short);
        assert_eq!(shorten_list("Syntax(1)"), "Syntax(1)");
    }

    #[test]
    fn damaged_copies_of_the_default_checkpoint_load_or_are_refused_never_panic() {
        use rand::{Rng, SeedableRng};
        let device = Device::flex();
        let config = ModelConfig::lamp_s();
        let good = default_checkpoint_bytes();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let (mut loaded, mut refused) = (0, 0);
        for round in 0..120 {
            let mut bytes = good.to_vec();
            match round % 4 {
                // Bytes of the header (the tensor table) overwritten.
                0 => {
                    for _ in 0..rng.random_range(1..8) {
                        let at = rng.random_range(0..4096);
                        bytes[at] = rng.random();
                    }
                }
                // Cut short.
                1 => bytes.truncate(rng.random_range(0..good.len())),
                // A length or offset field made huge.
                2 => {
                    let at = rng.random_range(0..256);
                    bytes[at..at + 4].copy_from_slice(&[0xff, 0xff, 0xff, 0x7f]);
                }
                // Weights overwritten with any bits, NaN and infinities among them.
                _ => {
                    for _ in 0..rng.random_range(1..64) {
                        let at = rng.random_range(4096..good.len());
                        bytes[at] = rng.random();
                    }
                }
            }
            let result =
                std::panic::catch_unwind(|| from_bytes(&config, &bytes, &device).map(|_| ()));
            match result {
                Ok(Ok(())) => loaded += 1,
                Ok(Err(e)) => {
                    assert!(e.to_string().starts_with("checkpoint <bytes>"), "{e}");
                    refused += 1;
                }
                Err(_) => panic!("round {round}: loading a damaged checkpoint panicked"),
            }
        }
        // Both outcomes occur: the damage is neither always harmless nor always fatal.
        assert!(
            loaded > 0 && refused > 0,
            "{loaded} loaded, {refused} refused"
        );
    }

    #[test]
    fn a_checkpoint_of_other_sizes_or_garbage_is_refused() {
        let device = Device::flex();
        let bytes = to_bytes(LampModel::new(&ModelConfig::mtr_s(), &device)).unwrap();
        let err = from_bytes(&ModelConfig::lamp_s(), &bytes, &device)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("does not fit model config `lamp-s`"), "{err}");
        assert!(err.len() < 1000, "{} bytes: {err}", err.len());
        assert!(from_bytes(&ModelConfig::lamp_s(), b"not a burnpack", &device).is_err());
        let err = load_file(
            &ModelConfig::lamp_s(),
            std::path::Path::new("/nonexistent/x.bpk"),
            &device,
        );
        assert!(matches!(err, Err(CheckpointError::Io { .. })));
    }
}

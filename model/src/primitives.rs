//! Motion primitives (stage 1): an autoencoder over future trajectories (60 x 2, agent
//! frame) whose bottleneck is vector-quantized by NSVQ, a plain VQ-VAE, or FSQ, all behind
//! [`Quantizer`]. The decoded codes are the primitives the intention queries start from.

use burn::module::Param;
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use rand::Rng;

use lamp_shared::limits::FUTURE_STEPS;

use crate::config::{ModelConfig, QuantizerKind};
use crate::nn::Mlp;

/// A learned codebook of K codes of width D_e (NSVQ and VQ-VAE).
#[derive(Module, Debug)]
pub struct Codebook {
    /// The codes, `[K, D_e]`.
    pub codes: Param<Tensor<2>>,
}

/// Finite scalar quantization: project to a few bounded dimensions, round each to one of
/// its levels (straight-through), project back.
#[derive(Module, Debug)]
pub struct Fsq {
    /// D_e to the quantized dimensions.
    pub down: Linear,
    /// Quantized dimensions back to D_e.
    pub up: Linear,
    /// Levels per quantized dimension.
    pub levels: Vec<usize>,
}

/// The quantizer of the primitive autoencoder.
#[allow(clippy::large_enum_variant)] // one per model; burn modules are not boxed
#[derive(Module, Debug)]
pub enum Quantizer {
    /// Noise-substitution VQ: in training z_q = z_e + ||z_e - e_k|| v / ||v||, v ~ N(0, I).
    Nsvq(Codebook),
    /// VQ-VAE: straight-through with codebook and commitment losses.
    Vq(Codebook),
    /// Finite scalar quantization.
    Fsq(Fsq),
}

/// What quantizing a batch of latents gives.
#[derive(Debug, Clone)]
pub struct Quantized {
    /// The quantized latents `[N, D_e]` (what the decoder sees).
    pub z_q: Tensor<2>,
    /// The index of the nearest code of each latent, `[N]`.
    pub indices: Tensor<1, Int>,
    /// The quantizer's own loss (VQ-VAE codebook + commitment; zero otherwise), `[1]`.
    pub loss: Tensor<1>,
}

/// Squared distances `[N, K]` between rows of `z [N, D]` and `codes [K, D]`.
pub fn squared_distances(z: Tensor<2>, codes: Tensor<2>) -> Tensor<2> {
    let zz = z.clone().powi_scalar(2).sum_dim(1); // [N, 1]
    let cc = codes.clone().powi_scalar(2).sum_dim(1).transpose(); // [1, K]
    let cross = z.matmul(codes.transpose()); // [N, K]
    (zz + cc - cross.mul_scalar(2.0)).clamp_min(0.0)
}

impl Fsq {
    fn levels_tensor(&self, device: &Device) -> Tensor<2> {
        let l: Vec<f32> = self.levels.iter().map(|&n| n as f32).collect();
        let n = l.len();
        Tensor::from_data(TensorData::new(l, [1, n]), device)
    }

    /// The normalised grid point of every code, `[K, dims]` in [-1, 1], code index
    /// `sum_i q_i * prod_{j<i} levels_j`.
    fn grid(&self, device: &Device) -> Tensor<2> {
        let k: usize = self.levels.iter().product();
        let dims = self.levels.len();
        let mut values = Vec::with_capacity(k * dims);
        for index in 0..k {
            let mut rest = index;
            for &n in &self.levels {
                let q = rest % n;
                rest /= n;
                values.push(q as f32 / (n - 1) as f32 * 2.0 - 1.0);
            }
        }
        Tensor::from_data(TensorData::new(values, [k, dims]), device)
    }

    fn quantize(&self, z_e: Tensor<2>) -> Quantized {
        let device = z_e.device();
        let [n, _] = z_e.dims();
        let dims = self.levels.len();
        let levels = self.levels_tensor(&device); // [1, dims]
        let y = (self.down.forward(z_e).tanh() + 1.0).mul_scalar(0.5) * (levels.clone() - 1.0);
        let rounded = y.clone().round();
        let q = y.clone() + (rounded.clone() - y).detach();
        let normalised = q / (levels - 1.0) * 2.0 - 1.0;
        let z_q = self.up.forward(normalised);
        let mut strides = Vec::with_capacity(dims);
        let mut s = 1usize;
        for &l in &self.levels {
            strides.push(s as f32);
            s *= l;
        }
        let strides = Tensor::<2>::from_data(TensorData::new(strides, [dims, 1]), &device);
        let indices = rounded.detach().matmul(strides).reshape([n]).round().int();
        Quantized {
            z_q,
            indices,
            loss: Tensor::zeros([1], &device),
        }
    }
}

impl Quantizer {
    /// A quantizer of the kind and sizes of `config`.
    pub fn new(config: &ModelConfig, device: &Device) -> Quantizer {
        let codebook = || Codebook {
            codes: Param::from_tensor(Tensor::random(
                [config.k, config.d_e],
                Distribution::Normal(0.0, 1.0),
                device,
            )),
        };
        match config.quantizer {
            QuantizerKind::Nsvq => Quantizer::Nsvq(codebook()),
            QuantizerKind::Vq => Quantizer::Vq(codebook()),
            QuantizerKind::Fsq => Quantizer::Fsq(Fsq {
                down: LinearConfig::new(config.d_e, config.fsq_levels.len()).init(device),
                up: LinearConfig::new(config.fsq_levels.len(), config.d_e).init(device),
                levels: config.fsq_levels.clone(),
            }),
        }
    }

    /// The K codes `[K, D_e]` as the decoder sees them (FSQ: its grid projected up).
    pub fn codes(&self) -> Tensor<2> {
        match self {
            Quantizer::Nsvq(c) | Quantizer::Vq(c) => c.codes.val(),
            Quantizer::Fsq(f) => {
                let device = f.up.weight.val().device();
                f.up.forward(f.grid(&device))
            }
        }
    }

    /// The nearest code of each latent `z_e [N, D_e]`, `[N]`.
    pub fn assign(&self, z_e: Tensor<2>) -> Tensor<1, Int> {
        match self {
            Quantizer::Nsvq(c) | Quantizer::Vq(c) => {
                let n = z_e.dims()[0];
                squared_distances(z_e, c.codes.val()).argmin(1).reshape([n])
            }
            Quantizer::Fsq(f) => f.quantize(z_e).indices,
        }
    }

    /// Quantizes `z_e [N, D_e]`: in training (`train`) with noise substitution (NSVQ) or
    /// the straight-through estimator (VQ-VAE, FSQ); otherwise the hard nearest code.
    pub fn quantize(&self, z_e: Tensor<2>, train: bool, vq_beta: f32) -> Quantized {
        let device = z_e.device();
        match self {
            Quantizer::Nsvq(c) => {
                let codes = c.codes.val();
                let [n, d] = z_e.dims();
                let indices = squared_distances(z_e.clone().detach(), codes.clone().detach())
                    .argmin(1)
                    .reshape([n]);
                let nearest = codes.select(0, indices.clone());
                let z_q = if train {
                    let residual_norm = (z_e.clone() - nearest)
                        .powi_scalar(2)
                        .sum_dim(1)
                        .add_scalar(1e-12)
                        .sqrt();
                    let v = Tensor::<2>::random([n, d], Distribution::Normal(0.0, 1.0), &device);
                    let v_norm = v.clone().powi_scalar(2).sum_dim(1).add_scalar(1e-12).sqrt();
                    z_e + residual_norm * v / v_norm
                } else {
                    nearest
                };
                Quantized {
                    z_q,
                    indices,
                    loss: Tensor::zeros([1], &device),
                }
            }
            Quantizer::Vq(c) => {
                let codes = c.codes.val();
                let n = z_e.dims()[0];
                let indices = squared_distances(z_e.clone().detach(), codes.clone().detach())
                    .argmin(1)
                    .reshape([n]);
                let nearest = codes.select(0, indices.clone());
                if train {
                    let codebook_loss = (z_e.clone().detach() - nearest.clone())
                        .powi_scalar(2)
                        .mean();
                    let commitment = (z_e.clone() - nearest.clone().detach())
                        .powi_scalar(2)
                        .mean();
                    let z_q = z_e.clone() + (nearest - z_e).detach();
                    Quantized {
                        z_q,
                        indices,
                        loss: codebook_loss + commitment.mul_scalar(vq_beta),
                    }
                } else {
                    Quantized {
                        z_q: nearest,
                        indices,
                        loss: Tensor::zeros([1], &device),
                    }
                }
            }
            Quantizer::Fsq(f) => f.quantize(z_e),
        }
    }

    /// Replaces every code whose `usage` count is zero by a copy of a used code (chosen in
    /// proportion to use) plus uniform noise of `noise` times the codebook's spread.
    /// Returns the quantizer and how many codes were replaced; FSQ has no codes to replace.
    pub fn replace_dead_codes(
        self,
        usage: &[u64],
        rng: &mut impl Rng,
        noise: f32,
    ) -> (Quantizer, usize) {
        let (Quantizer::Nsvq(codebook) | Quantizer::Vq(codebook)) = &self else {
            return (self, 0);
        };
        let total: u64 = usage.iter().sum();
        let codes = codebook.codes.val();
        let [k, d] = codes.dims();
        if total == 0 || usage.len() != k || usage.iter().all(|&u| u > 0) {
            return (self, 0);
        }
        let device = codes.device();
        let Ok(mut values) = codes.clone().into_data().try_to_vec::<f32>() else {
            return (self, 0);
        };
        // Spread of the used codes' values: the scale of the jitter.
        let used: Vec<f32> = (0..k)
            .filter(|&i| usage[i] > 0)
            .flat_map(|i| values[i * d..(i + 1) * d].to_vec())
            .collect();
        let mean = used.iter().sum::<f32>() / used.len().max(1) as f32;
        let spread = (used.iter().map(|v| (v - mean).powi(2)).sum::<f32>()
            / used.len().max(1) as f32)
            .sqrt()
            .max(1e-3);
        let mut replaced = 0;
        for dead in (0..k).filter(|&i| usage[i] == 0) {
            let mut pick = rng.random_range(0..total);
            let source = usage
                .iter()
                .position(|&u| {
                    if pick < u {
                        true
                    } else {
                        pick -= u;
                        false
                    }
                })
                .unwrap_or(0);
            for j in 0..d {
                let jitter = rng.random_range(-1.0f32..1.0) * noise * spread;
                values[dead * d + j] = values[source * d + j] + jitter;
            }
            replaced += 1;
        }
        let require_grad = codes.is_require_grad();
        let new_codes = Tensor::<2>::from_data(TensorData::new(values, [k, d]), &device)
            .set_require_grad(require_grad);
        let codebook = Codebook {
            codes: codebook.codes.clone().map(|_| new_codes),
        };
        let quantizer = match self {
            Quantizer::Vq(_) => Quantizer::Vq(codebook),
            _ => Quantizer::Nsvq(codebook),
        };
        (quantizer, replaced)
    }
}

/// How often each of the K codes is the nearest of a latent in `indices`.
pub fn code_usage(indices: Tensor<1, Int>, k: usize) -> Vec<u64> {
    let mut usage = vec![0u64; k];
    // Int tensors may be stored as i32 (flex): read them through a converting iterator.
    for i in indices.into_data().iter::<i64>() {
        if let Some(u) = usize::try_from(i).ok().and_then(|i| usage.get_mut(i)) {
            *u += 1;
        }
    }
    usage
}

/// The primitive autoencoder: future `[N, 60, 2]` (scaled agent frame) to a latent,
/// quantized, decoded back to `[N, 60, 2]`.
#[derive(Module, Debug)]
pub struct PrimitiveAutoencoder {
    /// Trajectory to latent z_e.
    pub encoder: Mlp,
    /// The vector quantizer.
    pub quantizer: Quantizer,
    /// Latent to trajectory.
    pub decoder: Mlp,
    /// Commitment weight of the VQ-VAE.
    pub vq_beta: f32,
    /// Degree of the Bernstein basis the decoder's output weights (0: the decoder gives
    /// the 60 points directly).
    pub path_basis: usize,
}

/// What the primitive autoencoder gives for a batch of trajectories.
#[derive(Debug, Clone)]
pub struct PrimitiveOutput {
    /// The reconstruction `[N, 60, 2]`.
    pub reconstruction: Tensor<3>,
    /// The encoder output z_e `[N, D_e]`.
    pub z_e: Tensor<2>,
    /// The quantization.
    pub quantized: Quantized,
}

impl PrimitiveAutoencoder {
    /// An autoencoder of the sizes of `config`.
    pub fn new(config: &ModelConfig, device: &Device) -> PrimitiveAutoencoder {
        let flat = FUTURE_STEPS * 2;
        PrimitiveAutoencoder {
            encoder: Mlp::new(flat, config.primitive_hidden, config.d_e, device),
            quantizer: Quantizer::new(config, device),
            decoder: Mlp::new(
                config.d_e,
                config.primitive_hidden,
                config.primitive_output_dim(),
                device,
            ),
            vq_beta: config.vq_beta,
            path_basis: config.path_basis,
        }
    }

    /// Latents `[N, D_e]` of trajectories `[N, 60, 2]`.
    pub fn encode(&self, trajectories: Tensor<3>) -> Tensor<2> {
        let n = trajectories.dims()[0];
        self.encoder
            .forward(trajectories.reshape([n, FUTURE_STEPS * 2]))
    }

    /// Trajectories `[N, 60, 2]` of latents `[N, D_e]`.
    pub fn decode(&self, z: Tensor<2>) -> Tensor<3> {
        let n = z.dims()[0];
        let out = self.decoder.forward(z);
        if self.path_basis > 0 {
            crate::basis::paths_from_coefficients(out, self.path_basis)
        } else {
            out.reshape([n, FUTURE_STEPS, 2])
        }
    }

    /// Encode, quantize (`train`: with noise substitution or straight-through), decode.
    pub fn forward(&self, trajectories: Tensor<3>, train: bool) -> PrimitiveOutput {
        let z_e = self.encode(trajectories);
        let quantized = self.quantizer.quantize(z_e.clone(), train, self.vq_beta);
        PrimitiveOutput {
            reconstruction: self.decode(quantized.z_q.clone()),
            z_e,
            quantized,
        }
    }

    /// The K decoded primitives `[K, 60, 2]`, index k from code e_k.
    pub fn primitives(&self) -> Tensor<3> {
        self.decode(self.quantizer.codes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn device() -> Device {
        Device::flex()
    }

    #[test]
    fn shapes_for_every_quantizer() {
        let dev = device();
        for (kind, levels) in [
            (QuantizerKind::Nsvq, vec![]),
            (QuantizerKind::Vq, vec![]),
            (QuantizerKind::Fsq, vec![4, 4, 4]),
        ] {
            let mut config = ModelConfig::lamp_s();
            config.quantizer = kind;
            config.fsq_levels = levels;
            config.validate().unwrap();
            let ae = PrimitiveAutoencoder::new(&config, &dev);
            let x = Tensor::<3>::random([5, FUTURE_STEPS, 2], Distribution::Normal(0.0, 1.0), &dev);
            for train in [true, false] {
                let out = ae.forward(x.clone(), train);
                assert_eq!(out.reconstruction.dims(), [5, FUTURE_STEPS, 2]);
                assert_eq!(out.z_e.dims(), [5, config.d_e]);
                assert_eq!(out.quantized.z_q.dims(), [5, config.d_e]);
                assert_eq!(out.quantized.indices.dims(), [5]);
                let idx = out
                    .quantized
                    .indices
                    .into_data()
                    .iter::<i64>()
                    .collect::<Vec<i64>>();
                assert!(
                    idx.iter().all(|&i| i >= 0 && (i as usize) < config.k),
                    "{kind:?} {idx:?}"
                );
            }
            assert_eq!(ae.primitives().dims(), [config.k, FUTURE_STEPS, 2]);
            assert_eq!(ae.quantizer.codes().dims(), [config.k, config.d_e]);
        }
    }

    #[test]
    fn nsvq_inference_is_the_hard_nearest_code() {
        let dev = device();
        let config = ModelConfig::lamp_s();
        let ae = PrimitiveAutoencoder::new(&config, &dev);
        let z = Tensor::<2>::random([7, config.d_e], Distribution::Normal(0.0, 1.0), &dev);
        let q = ae.quantizer.quantize(z, false, 0.25);
        let expected = ae.quantizer.codes().select(0, q.indices.clone());
        let diff = (q.z_q - expected).abs().max().into_scalar::<f32>();
        assert!(diff < 1e-6);
    }

    #[test]
    fn nsvq_passes_gradients_to_encoder_and_codebook() {
        let dev = device().autodiff();
        let config = ModelConfig::lamp_s();
        let ae = PrimitiveAutoencoder::new(&config, &dev);
        let x = Tensor::<3>::random([16, FUTURE_STEPS, 2], Distribution::Normal(0.0, 1.0), &dev);
        let out = ae.forward(x.clone(), true);
        let loss = (out.reconstruction - x).powi_scalar(2).mean();
        let grads = loss.backward();
        let enc = ae
            .encoder
            .hidden
            .weight
            .val()
            .grad(&grads)
            .expect("encoder gradient");
        let Quantizer::Nsvq(codebook) = &ae.quantizer else {
            panic!("lamp-s uses NSVQ");
        };
        let code = codebook
            .codes
            .val()
            .grad(&grads)
            .expect("codebook gradient");
        let enc_norm = enc.abs().sum().into_scalar::<f32>();
        let code_norm = code.abs().sum().into_scalar::<f32>();
        assert!(
            enc_norm > 0.0 && enc_norm.is_finite(),
            "encoder gradient {enc_norm}"
        );
        assert!(
            code_norm > 0.0 && code_norm.is_finite(),
            "codebook gradient {code_norm}"
        );
    }

    #[test]
    fn dead_code_replacement_revives_codes() {
        let dev = device();
        let mut config = ModelConfig::lamp_s();
        config.k = 16;
        config.l = 8;
        config.d_e = 4;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        // Codes 0 and 1 sit at two data clusters; the other 14 far away, never nearest.
        let mut codes = vec![0.0f32; 16 * 4];
        codes[..4].copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
        codes[4..8].copy_from_slice(&[-1.0, 0.0, 0.0, 0.0]);
        for i in 2..16 {
            codes[i * 4..i * 4 + 4].copy_from_slice(&[0.0, 50.0 + i as f32, 0.0, 0.0]);
        }
        let quantizer = Quantizer::Nsvq(Codebook {
            codes: Param::from_tensor(Tensor::from_data(TensorData::new(codes, [16, 4]), &dev)),
        });
        let data: Vec<f32> = (0..400)
            .flat_map(|i| {
                let centre = if i % 2 == 0 { 1.0 } else { -1.0 };
                let mut v = [centre, 0.0, 0.0, 0.0];
                for x in &mut v {
                    *x += rng.random_range(-0.3f32..0.3);
                }
                v
            })
            .collect();
        let z = Tensor::<2>::from_data(TensorData::new(data, [400, 4]), &dev);
        let before = code_usage(quantizer.assign(z.clone()), 16);
        assert_eq!(before.iter().filter(|&&u| u > 0).count(), 2, "{before:?}");
        let (quantizer, replaced) = quantizer.replace_dead_codes(&before, &mut rng, 0.1);
        assert_eq!(replaced, 14);
        let after = code_usage(quantizer.assign(z), 16);
        let used_after = after.iter().filter(|&&u| u > 0).count();
        assert!(used_after > 2, "no code revived: {after:?}");
        // Nothing to replace when every code is used.
        let full = vec![1u64; 16];
        assert_eq!(quantizer.replace_dead_codes(&full, &mut rng, 0.1).1, 0);
    }
}

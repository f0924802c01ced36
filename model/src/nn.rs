//! Building blocks: MLPs, PointNet polyline encoder, attention layers, positional encoding.
//!
//! Everything runs per-token work as one matmul over all tokens of the batch and uses
//! ReLU. Dropout ([`dropout`]) is off unless a config asks for it (`ModelConfig::dropout`),
//! and then only on the residual branches while training: burn's dropout on every
//! sublayer more than doubled a training forward on these CPUs.

use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::relu;
use burn::tensor::module::attention;
use burn::tensor::ops::AttentionModuleOptions;

/// Large negative value used to mask before a max-pool.
const MASKED: f32 = -1.0e9;

/// `x` with each value dropped (set to 0) with probability `p` and the others scaled by
/// `1 / (1 - p)`, when `x` is on an autodiff device (training); `x` as it is otherwise
/// (serving, validation) and where `p` is 0. As `burn::nn::Dropout`, without a module.
pub fn dropout<const D: usize>(x: Tensor<D>, p: f32) -> Tensor<D> {
    if p <= 0.0 || !x.is_autodiff() {
        return x;
    }
    let keep = 1.0 - f64::from(p);
    let kept = x.random_like(Distribution::Bernoulli(keep));
    x * kept * (1.0 / keep)
}

/// Linear, ReLU, Linear.
#[derive(Module, Debug)]
pub struct Mlp {
    /// First layer.
    pub hidden: Linear,
    /// Output layer.
    pub output: Linear,
}

impl Mlp {
    /// An MLP `input -> hidden -> output`.
    pub fn new(input: usize, hidden: usize, output: usize, device: &Device) -> Mlp {
        Mlp {
            hidden: LinearConfig::new(input, hidden).init(device),
            output: LinearConfig::new(hidden, output).init(device),
        }
    }

    /// Applies it over the last dimension.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.output.forward(relu(self.hidden.forward(x)))
    }
}

/// Applies a linear layer to `[.., d_in]` as one 2-D matmul over all rows.
pub fn linear_rows<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    let dims = x.dims();
    let rows: usize = dims[..D - 1].iter().product();
    let y = layer.forward(x.reshape([rows, dims[D - 1]]));
    let mut out = dims;
    out[D - 1] = y.dims()[1];
    y.reshape(out)
}

/// PointNet-style polyline encoder: a per-point MLP, a masked max-pool over the points,
/// and a projection to the token width.
#[derive(Module, Debug)]
pub struct PolylineEncoder {
    /// Per-point MLP.
    pub point_mlp: Mlp,
    /// Pooled features to the token width.
    pub out: Linear,
}

impl PolylineEncoder {
    /// An encoder of `input`-wide points into `d_model`-wide tokens.
    pub fn new(input: usize, hidden: usize, d_model: usize, device: &Device) -> PolylineEncoder {
        PolylineEncoder {
            point_mlp: Mlp::new(input, hidden, hidden, device),
            out: LinearConfig::new(hidden, d_model).init(device),
        }
    }

    /// `points [B, S, N, F]`, `point_valid [B, S, N]` to tokens `[B, S, d_model]`; a
    /// polyline with no valid point gives a zero token.
    pub fn forward(&self, points: Tensor<4>, point_valid: Tensor<3, Bool>) -> Tensor<3> {
        let [b, s, n, f] = points.dims();
        let x = points.reshape([b * s * n, f]);
        // No ReLU before the pool: max(relu(h)) = relu(max(h)), so it runs on the pooled rows.
        let h = self.point_mlp.forward(x);
        let hidden = h.dims()[1];
        let h = h.reshape([b * s, n, hidden]);
        let invalid = point_valid
            .bool_not()
            .reshape([b * s, n, 1])
            .expand([b * s, n, hidden]);
        let pooled = h
            .mask_fill(invalid, MASKED)
            .max_dim(1)
            .reshape([b * s, hidden]);
        // Rows without any valid point pooled to MASKED: clamp them to zero after ReLU.
        let pooled = relu(pooled);
        let out = self.out.forward(pooled);
        let d = out.dims()[1];
        out.reshape([b, s, d])
    }
}

/// Multi-head scaled dot-product attention of the projected queries `q [B, Sq, d]` over
/// the projected keys and values `kv [B, Sk, 2d]` (each token's `heads` key heads, then
/// its `heads` value heads), ignoring the keys where `key_invalid [B, Sk]` is true; the
/// heads' outputs side by side, `[B, Sq, d]`. A row with every key ignored attends to
/// nothing (zeros) when served.
fn multi_head_attention(
    q: Tensor<3>,
    kv: Tensor<3>,
    heads: usize,
    key_invalid: Option<Tensor<2, Bool>>,
) -> Tensor<3> {
    let [b, sq, d] = q.dims();
    let sk = kv.dims()[1];
    let (h, dk) = (heads, d / heads);
    let q = q.reshape([b, sq, h, dk]).swap_dims(1, 2);
    // Keys and values as views `[B, h, Sk, dk]` of the one projection: the attention reads
    // them in place, no copy before.
    let kv = kv.reshape([b, sk, 2 * h, dk]).swap_dims(1, 2);
    let k = kv.clone().narrow(1, 0, h);
    let v = kv.narrow(1, h, h);
    head_attention(q, k, v, key_invalid)
        .swap_dims(1, 2)
        .reshape([b, sq, d])
}

/// Scaled dot-product attention of `q [B, h, Sq, dk]` over `k` and `v` `[B, h, Sk, dk]`,
/// ignoring the keys where `key_invalid [B, Sk]` is true. On an autodiff device (training)
/// burn's fused attention op; otherwise (serving) two batched matmuls around a masked
/// softmax computed on the CPU in one pass per row, which for the many small attentions of
/// a scene (a batch row per target, a few dozen keys) is several times faster than the op.
/// A row with every key ignored attends to nothing (zeros).
fn head_attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    key_invalid: Option<Tensor<2, Bool>>,
) -> Tensor<4> {
    let [b, h, sq, dk] = q.dims();
    let sk = k.dims()[2];
    if q.is_autodiff() {
        let mask = key_invalid.map(|m| m.reshape([b, 1, 1, sk]).expand([b, h, sq, sk]));
        return attention(q, k, v, mask, None, AttentionModuleOptions::default());
    }
    let device = q.device();
    let fused = |q: Tensor<4>, k: Tensor<4>, v: Tensor<4>, key_invalid: Option<Tensor<2, Bool>>| {
        let mask = key_invalid.map(|m| m.reshape([b, 1, 1, sk]).expand([b, h, sq, sk]));
        attention(q, k, v, mask, None, AttentionModuleOptions::default())
    };
    // Batched over [b, h] on the strided head views: flex's matmul reads them in place,
    // where a reshape to [b * h, ..] would copy q, k and v first.
    let scores = q.clone().matmul(k.clone().swap_dims(2, 3));
    let invalid = match key_invalid
        .clone()
        .map(|m| m.into_data().try_into_vec::<bool>())
    {
        None => None,
        Some(Ok(mask)) => Some(mask),
        Some(Err(_)) => return fused(q, k, v, key_invalid),
    };
    let Ok(mut weights) = scores.into_data().try_into_vec::<f32>() else {
        return fused(q, k, v, key_invalid);
    };
    let scale = 1.0 / (dk as f32).sqrt();
    let rows_per_batch = h * sq;
    // In passes over the row, so that the scaling, the exponentials and the
    // normalisation vectorise (one loop testing each key's mask ran scalar, 8 % of a
    // dense scene's CPU time); the same values, summed in the same order.
    let softmax = |(row, values): (usize, &mut [f32])| {
        let batch = row / rows_per_batch;
        let mask = invalid
            .as_deref()
            .and_then(|m| m.get(batch * sk..(batch + 1) * sk));
        for x in values.iter_mut() {
            *x *= scale;
        }
        let mut max = f32::NEG_INFINITY;
        match mask {
            Some(mask) => {
                for (&x, &ignored) in values.iter().zip(mask) {
                    if !ignored && x > max {
                        max = x;
                    }
                }
            }
            None => {
                for &x in values.iter() {
                    if x > max {
                        max = x;
                    }
                }
            }
        }
        for x in values.iter_mut() {
            *x = crate::fast_math::exp_fast(*x - max);
        }
        if let Some(mask) = mask {
            for (x, &ignored) in values.iter_mut().zip(mask) {
                if ignored {
                    *x = 0.0;
                }
            }
        }
        let mut sum = 0.0f32;
        for &x in values.iter() {
            sum += x;
        }
        let norm = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        for x in values.iter_mut() {
            *x *= norm;
        }
    };
    {
        use rayon::prelude::*;
        weights
            .par_chunks_mut(sk.max(1))
            .enumerate()
            .with_min_len(256)
            .for_each(softmax);
    }
    let weights = Tensor::<4>::from_data(TensorData::new(weights, [b, h, sq, sk]), &device);
    weights.matmul(v)
}

/// Multi-head attention on burn's fused attention op, with a key padding mask.
#[derive(Module, Debug)]
pub struct Attention {
    /// Query projection.
    pub query: Linear,
    /// Key and value projection (one matmul).
    pub key_value: Linear,
    /// Output projection.
    pub output: Linear,
    /// Number of heads.
    pub heads: usize,
}

impl Attention {
    /// Attention of width `d_model` with `heads` heads.
    pub fn new(d_model: usize, heads: usize, device: &Device) -> Attention {
        Attention {
            query: LinearConfig::new(d_model, d_model).init(device),
            key_value: LinearConfig::new(d_model, 2 * d_model).init(device),
            output: LinearConfig::new(d_model, d_model).init(device),
            heads,
        }
    }

    /// `query [B, Sq, d]` attends to `memory [B, Sk, d]`; `key_invalid [B, Sk]`, where given,
    /// is true for keys to ignore.
    pub fn forward(
        &self,
        query: Tensor<3>,
        memory: Tensor<3>,
        key_invalid: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let q = linear_rows(&self.query, query);
        let kv = linear_rows(&self.key_value, memory);
        let ctx = multi_head_attention(q, kv, self.heads, key_invalid);
        linear_rows(&self.output, ctx)
    }

    /// `query [B, Sq, d]` attends to keys and values already projected: row b's are
    /// `source_kv [N, 2d]` (this attention's key and value projection of N shared tokens)
    /// at `index [B * Sk]`, plus `pose_kv [B, Sk, 2d]` (what each row adds to them, a
    /// relative pose embedded); `key_invalid [B, Sk]` as in [`Attention::forward`].
    pub fn forward_gathered(
        &self,
        query: Tensor<3>,
        source_kv: Tensor<2>,
        index: Tensor<1, Int>,
        pose_kv: Tensor<3>,
        key_invalid: Option<Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let [b, sk, width] = pose_kv.dims();
        let kv = source_kv.select(0, index).reshape([b, sk, width]) + pose_kv;
        let q = linear_rows(&self.query, query);
        let ctx = multi_head_attention(q, kv, self.heads, key_invalid);
        linear_rows(&self.output, ctx)
    }
}

/// Pre-norm transformer layer: self-attention over the tokens, then a feed-forward block.
#[derive(Module, Debug)]
pub struct EncoderLayer {
    /// Norm before attention.
    pub norm_attn: LayerNorm,
    /// Self-attention.
    pub attn: Attention,
    /// Norm before the feed-forward block.
    pub norm_ffn: LayerNorm,
    /// Feed-forward block.
    pub ffn: Mlp,
}

impl EncoderLayer {
    /// A layer of width `d_model`.
    pub fn new(d_model: usize, heads: usize, ffn_dim: usize, device: &Device) -> EncoderLayer {
        EncoderLayer {
            norm_attn: LayerNormConfig::new(d_model).init(device),
            attn: Attention::new(d_model, heads, device),
            norm_ffn: LayerNormConfig::new(d_model).init(device),
            ffn: Mlp::new(d_model, ffn_dim, d_model, device),
        }
    }

    /// `x [B, S, d]` with `invalid [B, S]` (padding) to `[B, S, d]`; `drop`: the
    /// residual branches' [`dropout`] while training.
    pub fn forward(&self, x: Tensor<3>, invalid: Tensor<2, Bool>, drop: f32) -> Tensor<3> {
        let n = self.norm_attn.forward(x.clone());
        let x = x + dropout(self.attn.forward(n.clone(), n, Some(invalid)), drop);
        let n = self.norm_ffn.forward(x.clone());
        x + dropout(self.ffn.forward(n), drop)
    }

    /// [`EncoderLayer::forward`] for the first token of each row alone: `x [B, S, d]`
    /// with `invalid [B, S]` to `[B, S, d]` where the first token has attended to all of
    /// its row's valid tokens (itself included) and the others are as given.
    pub fn forward_first(&self, x: Tensor<3>, invalid: Tensor<2, Bool>, drop: f32) -> Tensor<3> {
        let [b, s, d] = x.dims();
        let n = self.norm_attn.forward(x.clone());
        let first = x.clone().narrow(1, 0, 1);
        let attended = self
            .attn
            .forward(n.clone().narrow(1, 0, 1), n, Some(invalid));
        let first = first + dropout(attended, drop);
        let normed = self.norm_ffn.forward(first.clone());
        let first = first + dropout(self.ffn.forward(normed), drop);
        if s == 1 {
            return first;
        }
        Tensor::cat(vec![first, x.narrow(1, 1, s - 1)], 1).reshape([b, s, d])
    }
}

/// Pre-norm decoder layer: self-attention among the queries, cross-attention to the
/// encoded tokens, a feed-forward block.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Norm before self-attention.
    pub norm_self: LayerNorm,
    /// Self-attention among the queries.
    pub self_attn: Attention,
    /// Norm before cross-attention.
    pub norm_cross: LayerNorm,
    /// Cross-attention to agent and map tokens.
    pub cross_attn: Attention,
    /// Norm before the feed-forward block.
    pub norm_ffn: LayerNorm,
    /// Feed-forward block.
    pub ffn: Mlp,
}

impl DecoderLayer {
    /// A layer of width `d_model`.
    pub fn new(d_model: usize, heads: usize, ffn_dim: usize, device: &Device) -> DecoderLayer {
        DecoderLayer {
            norm_self: LayerNormConfig::new(d_model).init(device),
            self_attn: Attention::new(d_model, heads, device),
            norm_cross: LayerNormConfig::new(d_model).init(device),
            cross_attn: Attention::new(d_model, heads, device),
            norm_ffn: LayerNormConfig::new(d_model).init(device),
            ffn: Mlp::new(d_model, ffn_dim, d_model, device),
        }
    }

    /// `queries [B, L, d]` (with their position embedding `query_pos [B, L, d]` added before
    /// attention) over `memory [B, S, d]` with `memory_invalid [B, S]`; `drop`: the
    /// residual branches' [`dropout`] while training.
    pub fn forward(
        &self,
        queries: Tensor<3>,
        query_pos: Tensor<3>,
        memory: Tensor<3>,
        memory_invalid: Tensor<2, Bool>,
        drop: f32,
    ) -> Tensor<3> {
        let n = self.norm_self.forward(queries.clone()) + query_pos.clone();
        let x = queries + dropout(self.self_attn.forward(n.clone(), n, None), drop);
        let n = self.norm_cross.forward(x.clone()) + query_pos;
        let attended = self.cross_attn.forward(n, memory, Some(memory_invalid));
        let x = x + dropout(attended, drop);
        let n = self.norm_ffn.forward(x.clone());
        x + dropout(self.ffn.forward(n), drop)
    }
}

/// Sinusoidal encoding of 2-D points: `[.., 2]` to `[.., 4 * bands]`
/// (sin and cos of x and y at `bands` frequencies, the finest at `1 / min_wavelength`).
pub fn sine_encoding<const D: usize>(
    points: Tensor<D>,
    bands: usize,
    max_wavelength: f32,
) -> Tensor<D> {
    let device = points.device();
    let freqs: Vec<f32> = (0..bands)
        .map(|i| std::f32::consts::TAU / (max_wavelength * (0.5f32).powi(i as i32)))
        .collect();
    let dims = points.dims();
    let mut out_dims = dims;
    out_dims[D - 1] = 4 * bands;
    // Serving: in one pass on the CPU, the same products and functions as the tensor ops
    // below (a dozen small ops per decoder layer otherwise).
    if !points.is_autodiff()
        && let Ok(values) = points.clone().into_data().try_into_vec::<f32>()
    {
        let mut out = Vec::with_capacity(values.len() / 2 * 4 * bands);
        for point in values.chunks_exact(2) {
            for &coordinate in point {
                out.extend(freqs.iter().map(|&f| (coordinate * f).sin()));
                out.extend(freqs.iter().map(|&f| (coordinate * f).cos()));
            }
        }
        return Tensor::from_data(TensorData::new(out, out_dims), &device);
    }
    sine_encoding_ops(points, &freqs)
}

/// [`sine_encoding`] in tensor ops, at the frequencies `freqs` (what autodiff sees).
fn sine_encoding_ops<const D: usize>(points: Tensor<D>, freqs: &[f32]) -> Tensor<D> {
    let device = points.device();
    let bands = freqs.len();
    let dims = points.dims();
    let freqs = freqs.to_vec();
    let mut shape = [1usize; D];
    shape[D - 1] = bands;
    let freqs = Tensor::<1>::from_data(TensorData::new(freqs, [bands]), &device).reshape(shape);
    let x = points.clone().narrow(D - 1, 0, 1);
    let y = points.narrow(D - 1, 1, 1);
    let mut rep = dims;
    rep[D - 1] = bands;
    let ax = x.expand(rep) * freqs.clone();
    let ay = y.expand(rep) * freqs;
    Tensor::cat(
        vec![ax.clone().sin(), ax.cos(), ay.clone().sin(), ay.cos()],
        D - 1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_drops_only_while_training_and_keeps_the_mean() {
        let values: Vec<f32> = (0..20_000).map(|i| 1.0 + (i % 7) as f32).collect();
        let mean: f32 = values.iter().sum::<f32>() / values.len() as f32;
        let on = |device: &Device| {
            Tensor::<2>::from_data(TensorData::new(values.clone(), [200, 100]), device)
        };
        let serving = Device::flex();
        let training = serving.clone().autodiff();
        training.seed(7);
        let same = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap() == values;
        assert!(same(dropout(on(&serving), 0.3)), "no dropout off autodiff");
        assert!(same(dropout(on(&training), 0.0)), "no dropout at p = 0");
        let dropped = dropout(on(&training), 0.3)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let zeros = dropped.iter().filter(|&&v| v == 0.0).count() as f32 / 20_000.0;
        assert!((zeros - 0.3).abs() < 0.02, "{zeros} of the values dropped");
        for (&d, &v) in dropped.iter().zip(&values) {
            assert!(d == 0.0 || (d - v / 0.7).abs() < 1e-4, "{d} from {v}");
        }
        let kept_mean = dropped.iter().sum::<f32>() / 20_000.0;
        assert!(
            (kept_mean / mean - 1.0).abs() < 0.03,
            "{kept_mean} against {mean}"
        );
    }

    #[test]
    fn the_serving_attention_is_burns_fused_attention() {
        let device = Device::flex();
        let (b, h, sq, sk, dk) = (5, 4, 7, 11, 16);
        let d = h * dk;
        let draw =
            |shape: [usize; 3]| Tensor::<3>::random(shape, Distribution::Normal(0.0, 2.0), &device);
        let (q, kv) = (draw([b, sq, d]), draw([b, sk, 2 * d]));
        // Row 2 ignores its first five keys, row 4 all but its last, row 3 all of them.
        let invalid: Vec<bool> = (0..b * sk)
            .map(|i| {
                (i / sk == 2 && i % sk < 5) || (i / sk == 4 && i % sk != sk - 1) || i / sk == 3
            })
            .collect();
        let invalid = Tensor::<2, Bool>::from_data(TensorData::new(invalid, [b, sk]), &device);
        for mask in [None, Some(invalid)] {
            // burn's op on the head views, as training computes it.
            let heads = |t: Tensor<3>, s: usize| t.reshape([b, s, h, dk]).swap_dims(1, 2);
            let fused = attention(
                heads(q.clone(), sq),
                heads(kv.clone().narrow(2, 0, d), sk),
                heads(kv.clone().narrow(2, d, d), sk),
                mask.clone()
                    .map(|m| m.reshape([b, 1, 1, sk]).expand([b, h, sq, sk])),
                None,
                AttentionModuleOptions::default(),
            )
            .swap_dims(1, 2)
            .reshape([b, sq, d]);
            let ours = multi_head_attention(q.clone(), kv.clone(), h, mask.clone());
            assert_eq!(ours.dims(), [b, sq, d]);
            let rows = |t: Tensor<3>, r: usize| t.narrow(0, r, 1);
            for r in 0..b {
                let worst = (rows(ours.clone(), r) - rows(fused.clone(), r))
                    .abs()
                    .max()
                    .into_scalar::<f32>();
                if mask.is_some() && r == 3 {
                    // Every key ignored: nothing attended (burn's op averages them).
                    let most = rows(ours.clone(), r).abs().max().into_scalar::<f32>();
                    assert_eq!(most, 0.0);
                } else {
                    assert!(worst < 1e-4, "row {r}: {worst}");
                }
            }
        }
    }

    #[test]
    fn the_serving_sine_encoding_is_the_tensor_ops() {
        let device = Device::flex();
        let points = Tensor::<3>::random([3, 5, 2], Distribution::Normal(0.0, 3.0), &device);
        let served = sine_encoding(points.clone(), 8, 8.0);
        assert_eq!(served.dims(), [3, 5, 32]);
        // The tensor ops, as training runs them.
        let freqs: Vec<f32> = (0..8)
            .map(|i| std::f32::consts::TAU / (8.0 * 0.5f32.powi(i)))
            .collect();
        let ops = sine_encoding_ops(points, &freqs);
        let worst = (served - ops).abs().max().into_scalar::<f32>();
        assert_eq!(worst, 0.0);
    }

    #[test]
    fn forward_first_is_the_layer_for_the_first_token_and_leaves_the_others() {
        let device = Device::flex();
        let (b, s, d) = (3, 6, 16);
        let layer = EncoderLayer::new(d, 4, 32, &device);
        let x = Tensor::<3>::random([b, s, d], Distribution::Normal(0.0, 1.0), &device);
        // Row 1 pads its last two tokens.
        let invalid = || {
            let rows: Vec<bool> = (0..b * s).map(|i| i / s == 1 && i % s >= 4).collect();
            Tensor::<2, Bool>::from_data(TensorData::new(rows, [b, s]), &device)
        };
        let worst = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
        let full = layer.forward(x.clone(), invalid(), 0.0);
        let first = layer.forward_first(x.clone(), invalid(), 0.0);
        assert_eq!(first.dims(), [b, s, d]);
        let head = |t: &Tensor<3>| t.clone().narrow(1, 0, 1);
        let rest = |t: &Tensor<3>| t.clone().narrow(1, 1, s - 1);
        assert!(worst(head(&first), head(&full)) < 1e-5);
        assert_eq!(worst(rest(&first), rest(&x)), 0.0);
        // Padded tokens change nothing: row 1's padding replaced, its first token is the same.
        let mut values = x.clone().into_data().try_to_vec::<f32>().unwrap();
        for v in &mut values[(s + 4) * d..2 * s * d] {
            *v = 100.0;
        }
        let padded = Tensor::<3>::from_data(TensorData::new(values, [b, s, d]), &device);
        let again = layer.forward_first(padded, invalid(), 0.0);
        assert!(worst(head(&again), head(&first)) < 1e-5);
    }
}

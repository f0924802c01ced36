//! The LAMP network: MTR-style backbone (polyline encoders, transformer encoder, dense
//! future head), intention queries from motion primitives (or k-means endpoints for the
//! MTR-style baseline), the intention selector, and the refining decoder with a GMM head.
//!
//! Internally every position is in the scaled agent frame (metres times
//! [`crate::features::POSITION_SCALE`]); [`ModelOutput`] converts back to metres.

use burn::module::Param;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;

use lamp_shared::limits::FUTURE_STEPS;

use crate::config::{
    AGENT_STEP_FEATURES, Backbone, ENDPOINT_BANDS, GMM_PARAMS, IntentionKind, MAP_POINT_FEATURES,
    ModelConfig, PathForm, RELPOSE_FEATURES,
};
use crate::features::{BatchTensors, IntentionTensors, POSITION_SCALE, REFERENCE_SPACING_M};
use crate::nn::{DecoderLayer, EncoderLayer, Mlp, PolylineEncoder, linear_rows, sine_encoding};
use crate::primitives::PrimitiveAutoencoder;
use crate::scene::{SceneEncoderLayer, SceneTensors};

/// Longest wavelength of the endpoint encoding, in scaled units (160 m).
const PE_MAX_WAVELENGTH: f32 = 8.0;

/// The LAMP model (or its MTR-style baseline, by [`ModelConfig::intention`]).
#[derive(Module, Debug)]
pub struct LampModel {
    /// PointNet encoder of agent histories.
    pub agent_encoder: PolylineEncoder,
    /// PointNet encoder of map polylines.
    pub map_encoder: PolylineEncoder,
    /// Embedding of each token's position, added to the token.
    pub token_pos: Linear,
    /// Transformer encoder layers over all tokens.
    pub encoder: Vec<EncoderLayer>,
    /// Norm after the encoder.
    pub encoder_norm: LayerNorm,
    /// Dense future prediction of every context agent (auxiliary loss L_DMP).
    pub dense_head: Mlp,
    /// Motion-primitive autoencoder (trained in stage 1, frozen in stage 2).
    pub primitives: PrimitiveAutoencoder,
    /// k-means endpoint intentions `[K, 2]` (scaled) of the MTR-style baseline.
    pub anchors: Option<Param<Tensor<2>>>,
    /// MLP over the sinusoidal encoding of an intention's endpoint.
    pub endpoint_mlp: Mlp,
    /// Intention query (code and embedded endpoint) to the token width.
    pub query_proj: Linear,
    /// Selector: the target's context projected against the queries.
    pub selector_context: Option<Linear>,
    /// Selector: the queries projected against the context.
    pub selector_query: Option<Linear>,
    /// Decoder layers.
    pub decoder: Vec<DecoderLayer>,
    /// Embedding of the current path endpoint, the query position of the next layer.
    pub query_pos: Mlp,
    /// GMM head of each decoder layer: the path (see [`PathForm`]), log sigma and rho per
    /// future step, and a score.
    pub heads: Vec<Linear>,
    /// Scene backbone: the embedding of a token's pose in another's frame (shared by the
    /// scene encoder and the targets' contexts); `None` for the per-target backbone.
    pub relpose: Option<Mlp>,
    /// Scene backbone: the scene encoder layers (empty for the per-target backbone).
    pub scene_encoder: Vec<SceneEncoderLayer>,
    /// Scene backbone: the embedded pose of a context token in the target's frame, added
    /// to the token.
    pub context_pose: Option<Linear>,
    /// Scene backbone: the layers in which each target's own token attends to its
    /// context (`target_context_layers`; empty for none and for the per-target backbone).
    pub target_context: Vec<EncoderLayer>,
    /// The configuration it was built with.
    #[module(skip)]
    pub config: ModelConfig,
    /// Serving ([`crate::predictor::ScenePredictor`] sets it): the decoder's heads give the
    /// means and scores alone (log sigma and rho are zero) and the dense future is
    /// zero, as serving reads nothing else; training leaves it off.
    #[module(skip)]
    pub serving: bool,
}

/// What one decoder layer predicts, scaled agent frame.
#[derive(Debug, Clone)]
pub struct LayerPrediction {
    /// Means `[B, L, 60, 2]`.
    pub mu: Tensor<4>,
    /// Log standard deviations `[B, L, 60, 2]`.
    pub log_sigma: Tensor<4>,
    /// Correlations `[B, L, 60]`, in (-1, 1).
    pub rho: Tensor<3>,
    /// Mode scores (logits) `[B, L]`.
    pub scores: Tensor<2>,
}

/// What a forward pass gives.
#[derive(Debug, Clone)]
pub struct ModelOutput {
    /// The prediction of each decoder layer, the last is the final one.
    pub layers: Vec<LayerPrediction>,
    /// Selector logits over the K intentions `[B, K]` (LAMP only).
    pub selector_logits: Option<Tensor<2>>,
    /// Which intentions went to the decoder `[B, L]`.
    pub selected: Tensor<2, Int>,
    /// The paths of those intentions `[B, L, 60, 2]` (scaled target frame): the
    /// primitives (LAMP) or the straight lines to the anchors (MTR).
    pub intention_paths: Tensor<4>,
    /// Dense future of every context agent `[B, A, 60, 2]`, scaled target frame.
    pub dense_future: Tensor<4>,
}

/// What every target of a forward pass shares ([`LampModel::shared_queries`]).
#[derive(Debug, Clone)]
pub struct SharedQueries {
    /// The K intention queries `[K, d]`.
    pub queries: Tensor<2>,
    /// Their paths `[K, 60, 2]` (scaled).
    pub paths: Tensor<3>,
    /// The selector's projection of the queries `[K, d]` (LAMP only).
    pub selector_keys: Option<Tensor<2>>,
}

/// Which intentions the selector keeps for each target ([`LampModel::select`]).
#[derive(Debug, Clone)]
pub struct Selection {
    /// Selector logits over the K intentions `[B, K]` (LAMP only).
    pub logits: Option<Tensor<2>>,
    /// The intentions kept `[B, L]`, in decoding order.
    pub selected: Tensor<2, Int>,
}

/// The intentions `selected [B, L]` of each target's own `[B, K, ..]` intentions.
fn pick_intentions(
    own: &IntentionTensors,
    selected: &Tensor<2, Int>,
    k: usize,
) -> IntentionTensors {
    let [b, l] = selected.dims();
    // Row b * K + k of target b's intention k: a select over whole rows is far cheaper
    // than an element-wise gather.
    let offsets = Tensor::<1, Int>::arange(0..b as i64, &selected.device())
        .mul_scalar(k as i64)
        .reshape([b, 1]);
    let rows = (selected.clone() + offsets).reshape([b * l]);
    let pick = |values: &Tensor<4>| {
        let [_, _, n, c] = values.dims();
        values
            .clone()
            .reshape([b * k, n, c])
            .select(0, rows.clone())
            .reshape([b, l, n, c])
    };
    let pick_steps = |values: &Tensor<3>| {
        values
            .clone()
            .reshape([b * k, FUTURE_STEPS])
            .select(0, rows.clone())
            .reshape([b, l, FUTURE_STEPS])
    };
    IntentionTensors {
        paths: pick(&own.paths),
        reference: pick(&own.reference),
        travel: pick_steps(&own.travel),
        lateral: pick_steps(&own.lateral),
        // The rows of served intentions are the selected ones already.
        rows: None,
    }
}

/// The initial MTR-style anchors: a fan of endpoints ahead of the agent (scaled units),
/// replaced by k-means endpoints of the training set.
fn fan_anchors(k: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(k * 2);
    let rings = [2.0f32, 10.0, 25.0, 45.0, 70.0];
    for i in 0..k {
        let ring = rings[i % rings.len()];
        let j = i / rings.len();
        let per_ring = k.div_ceil(rings.len()).max(1);
        let angle = -0.9 + 1.8 * (j as f32 + 0.5) / per_ring as f32;
        out.push(ring * angle.cos() * POSITION_SCALE);
        out.push(ring * angle.sin() * POSITION_SCALE);
    }
    out
}

impl LampModel {
    /// A freshly initialised model of the sizes of `config` on `device`.
    pub fn new(config: &ModelConfig, device: &Device) -> LampModel {
        let d = config.d_model;
        let lamp = config.intention == IntentionKind::Lamp;
        let scene = config.backbone == Backbone::Scene;
        let dr = config.relpose_hidden;
        LampModel {
            agent_encoder: PolylineEncoder::new(
                AGENT_STEP_FEATURES,
                config.polyline_hidden,
                d,
                device,
            ),
            map_encoder: PolylineEncoder::new(
                MAP_POINT_FEATURES,
                config.polyline_hidden,
                d,
                device,
            ),
            token_pos: LinearConfig::new(2, d).init(device),
            encoder: (0..if scene { 0 } else { config.encoder_layers })
                .map(|_| EncoderLayer::new(d, config.heads, config.ffn_dim, device))
                .collect(),
            encoder_norm: LayerNormConfig::new(d).init(device),
            dense_head: Mlp::new(d, d, FUTURE_STEPS * 2, device),
            primitives: PrimitiveAutoencoder::new(config, device),
            anchors: (!lamp).then(|| {
                Param::from_tensor(Tensor::from_data(
                    TensorData::new(fan_anchors(config.k), [config.k, 2]),
                    device,
                ))
            }),
            endpoint_mlp: Mlp::new(4 * ENDPOINT_BANDS, d, d, device),
            query_proj: LinearConfig::new(config.query_input_dim(), d).init(device),
            selector_context: lamp.then(|| LinearConfig::new(d, d).init(device)),
            selector_query: lamp.then(|| LinearConfig::new(d, d).init(device)),
            decoder: (0..config.decoder_layers)
                .map(|_| DecoderLayer::new(d, config.heads, config.ffn_dim, device))
                .collect(),
            query_pos: Mlp::new(4 * ENDPOINT_BANDS, d, d, device),
            heads: (0..config.decoder_layers)
                .map(|_| LinearConfig::new(d, config.head_output_dim()).init(device))
                .collect(),
            relpose: scene.then(|| Mlp::new(RELPOSE_FEATURES, dr, dr, device)),
            scene_encoder: (0..if scene { config.encoder_layers } else { 0 })
                .map(|_| SceneEncoderLayer::new(d, config.heads, config.ffn_dim, dr, device))
                .collect(),
            context_pose: scene.then(|| LinearConfig::new(dr, d).init(device)),
            target_context: (0..config.target_context_layers)
                .filter(|_| scene)
                .map(|_| EncoderLayer::new(d, config.heads, config.ffn_dim, device))
                .collect(),
            config: config.clone(),
            serving: false,
        }
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.num_params()
    }

    /// The K intention queries `[K, d]` and their initial paths `[K, 60, 2]` (scaled).
    /// LAMP: Q_k = proj(concat(e_k, MLP(PE(endpoint of primitive k)))), path = primitive k;
    /// MTR: Q_k = proj(MLP(PE(anchor k))), path = straight line to anchor k.
    /// In LAMP the codebook and primitive decoder are detached (frozen in stage 2).
    pub fn intention_queries(&self) -> (Tensor<2>, Tensor<3>) {
        let k = self.config.k;
        match &self.anchors {
            None => {
                let codes = self.primitives.quantizer.codes().detach();
                let paths = self.primitives.decode(codes.clone()).detach();
                let endpoints = paths.clone().narrow(1, FUTURE_STEPS - 1, 1).reshape([k, 2]);
                let pe = self.endpoint_mlp.forward(sine_encoding(
                    endpoints,
                    ENDPOINT_BANDS,
                    PE_MAX_WAVELENGTH,
                ));
                let q = self.query_proj.forward(Tensor::cat(vec![codes, pe], 1));
                (q, paths)
            }
            Some(anchors) => {
                let anchors = anchors.val().detach();
                let device = anchors.device();
                let pe = self.endpoint_mlp.forward(sine_encoding(
                    anchors.clone(),
                    ENDPOINT_BANDS,
                    PE_MAX_WAVELENGTH,
                ));
                let q = self.query_proj.forward(pe);
                let fractions: Vec<f32> = (1..=FUTURE_STEPS)
                    .map(|t| t as f32 / FUTURE_STEPS as f32)
                    .collect();
                let fractions = Tensor::<3>::from_data(
                    TensorData::new(fractions, [1, FUTURE_STEPS, 1]),
                    &device,
                );
                let paths = anchors.reshape([k, 1, 2]) * fractions;
                (q, paths)
            }
        }
    }

    /// Encodes the tokens: `(memory [B, S, d], invalid [B, S])`, agents first (slot 0 is the
    /// target), then map polylines. The scene backbone reads `batch.scene` alone
    /// ([`LampModel::encode_scene`]).
    ///
    /// # Panics
    /// For a scene-backbone model given a batch without its scene tensors (a batch built
    /// by [`crate::features::batch_tensors`] alone): the callers of this crate always
    /// build them ([`crate::train::collate`], [`crate::predictor::ScenePredictor`]).
    pub fn encode(&self, batch: &BatchTensors) -> (Tensor<3>, Tensor<2, Bool>) {
        if self.config.backbone == Backbone::Scene {
            let scene = batch
                .scene
                .as_ref()
                .expect("a scene-backbone model is given its batch's scene tensors");
            return self.encode_scene(scene);
        }
        let agents = self
            .agent_encoder
            .forward(batch.agents.clone(), batch.agent_step_valid.clone());
        let map = self
            .map_encoder
            .forward(batch.map.clone(), batch.map_point_valid.clone());
        let tokens = Tensor::cat(vec![agents, map], 1);
        let pos = Tensor::cat(vec![batch.agent_pos.clone(), batch.map_pos.clone()], 1);
        let mut x = tokens + linear_rows(&self.token_pos, pos);
        let invalid =
            Tensor::cat(vec![batch.agent_valid.clone(), batch.map_valid.clone()], 1).bool_not();
        for layer in &self.encoder {
            x = layer.forward(x, invalid.clone(), self.config.dropout);
        }
        (self.encoder_norm.forward(x), invalid)
    }

    /// The scene backbone's encoding ([`crate::scene`]): every token of the scenes once,
    /// then each target's context tokens with their pose in its frame, as
    /// `(memory [B, M, d], invalid [B, M])` in the slots [`LampModel::encode`] gives.
    pub fn encode_scene(&self, scene: &SceneTensors) -> (Tensor<3>, Tensor<2, Bool>) {
        let d = self.config.d_model;
        let encode_agents = || {
            self.agent_encoder
                .forward(scene.agents.clone(), scene.agent_step_valid.clone())
        };
        let encode_map = || {
            self.map_encoder
                .forward(scene.map.clone(), scene.map_point_valid.clone())
        };
        // Serving encodes the agents and the map side by side, and each encoder layer's
        // tokens in parts, on rayon's pool (their ops are too small for burn to spread
        // over the cores); training keeps one graph.
        let parts = if self.serving {
            rayon::current_num_threads().clamp(1, 4)
        } else {
            1
        };
        let (agents, map) = if parts > 1 {
            rayon::join(encode_agents, encode_map)
        } else {
            (encode_agents(), encode_map())
        };
        let [_, a, _] = agents.dims();
        let [_, p, _] = map.dims();
        // The empty piece of a scene without map tokens is left out.
        let map = map.reshape([p, d]).narrow(0, 0, scene.map_tokens);
        let mut x = Tensor::cat(vec![agents.reshape([a, d]), map], 0);
        let embed = |pose: Tensor<3>| match &self.relpose {
            Some(mlp) => relu(mlp.forward(pose)),
            None => pose,
        };
        let neighbour_pose = crate::scene::in_parts(x.dims()[0], parts, |first, len| {
            embed(scene.neighbour_pose.clone().narrow(0, first, len))
        });
        for layer in &self.scene_encoder {
            x = layer.forward_in_parts(
                x,
                scene.neighbours.clone(),
                neighbour_pose.clone(),
                scene.neighbour_invalid.clone(),
                parts,
                self.config.dropout,
            );
        }
        let x = self.encoder_norm.forward(x);
        let [b, m] = scene.context_invalid.dims();
        // Each target's context, its targets in parts side by side as above.
        let memory = crate::scene::in_parts(b, parts, |first, len| {
            let memory = x
                .clone()
                .select(0, scene.context.clone().narrow(0, first * m, len * m))
                .reshape([len, m, d]);
            let mut memory = match &self.context_pose {
                Some(proj) => {
                    let pose = scene.context_pose.clone().narrow(0, first, len);
                    memory + linear_rows(proj, embed(pose))
                }
                None => memory,
            };
            if !self.target_context.is_empty() {
                let invalid = scene.context_invalid.clone().narrow(0, first, len);
                for layer in &self.target_context {
                    memory = layer.forward_first(memory, invalid.clone(), self.config.dropout);
                }
            }
            memory
        });
        (memory, scene.context_invalid.clone())
    }

    /// What every target of a forward pass shares: the intention queries, their paths
    /// and the selector's projection of the queries. The weights alone set them, so a
    /// frozen model (serving) computes them once ([`LampModel::forward_with`]).
    pub fn shared_queries(&self) -> SharedQueries {
        let (queries, paths) = self.intention_queries();
        let selector_keys = self
            .selector_query
            .as_ref()
            .map(|q_proj| q_proj.forward(queries.clone()));
        SharedQueries {
            queries,
            paths,
            selector_keys,
        }
    }

    /// The forward pass over a batch of targets.
    pub fn forward(&self, batch: &BatchTensors) -> ModelOutput {
        self.forward_with(batch, &self.shared_queries())
    }

    /// The forward pass over a batch of targets with the queries of
    /// [`LampModel::shared_queries`] (of this model's weights).
    pub fn forward_with(&self, batch: &BatchTensors, shared: &SharedQueries) -> ModelOutput {
        let (memory, invalid) = self.encode(batch);
        self.decode(batch, memory, invalid, shared)
    }

    /// The part of the forward pass after [`LampModel::encode`]: the dense future, the
    /// selector and the decoder, for the targets of `batch` with their encoded tokens
    /// `memory [B, S, d]` and padding `invalid [B, S]`.
    pub fn decode(
        &self,
        batch: &BatchTensors,
        memory: Tensor<3>,
        invalid: Tensor<2, Bool>,
        shared: &SharedQueries,
    ) -> ModelOutput {
        let selection = self.select(&memory, shared);
        let own = batch
            .intentions
            .as_ref()
            .map(|own| pick_intentions(own, &selection.selected, self.config.k));
        self.decode_selected(memory, invalid, shared, selection, own)
    }

    /// The selector (LAMP: the top L of the targets' context against the intention
    /// queries, `spaced_top` where the config spaces them) or every intention (MTR), from
    /// the encoded tokens `memory [B, S, d]`.
    pub fn select(&self, memory: &Tensor<3>, shared: &SharedQueries) -> Selection {
        let config = &self.config;
        let [b, _, d] = memory.dims();
        let (k, l) = (config.k, config.l);
        let device = memory.device();
        let (logits, selected) = match (&self.selector_context, &shared.selector_keys) {
            (Some(ctx_proj), Some(q)) => {
                let context = memory.clone().narrow(1, 0, 1).reshape([b, d]);
                let c = ctx_proj.forward(context);
                let logits = c
                    .matmul(q.clone().transpose())
                    .div_scalar((d as f32).sqrt());
                let idx = if config.selection_spacing > 0.0 {
                    spaced_top(
                        logits.clone(),
                        shared
                            .paths
                            .clone()
                            .narrow(1, FUTURE_STEPS - 1, 1)
                            .reshape([k, 2]),
                        l,
                        config.selection_spacing * POSITION_SCALE,
                    )
                } else {
                    logits.clone().topk_with_indices(l, 1).1
                };
                (Some(logits), idx)
            }
            _ => {
                let all: Vec<i64> = (0..b).flat_map(|_| 0..k as i64).collect();
                (
                    None,
                    Tensor::<2, Int>::from_data(TensorData::new(all, [b, k]), &device),
                )
            }
        };
        Selection { logits, selected }
    }

    /// The dense future and the decoder for the targets of `memory [B, S, d]` (padding
    /// `invalid [B, S]`) and their `selection`; `intentions`, where given, holds each
    /// target's own selected intentions `[B, L, ..]` (in the order of the selection;
    /// served, their Frenet state as CPU rows: [`crate::features::stack_served_intentions`]),
    /// otherwise the decoder starts from the shared paths.
    pub fn decode_selected(
        &self,
        memory: Tensor<3>,
        invalid: Tensor<2, Bool>,
        shared: &SharedQueries,
        selection: Selection,
        mut intentions: Option<IntentionTensors>,
    ) -> ModelOutput {
        let config = &self.config;
        let [b, _, d] = memory.dims();
        let a = config.n_agents_ctx;

        // Serving's stand-ins for outputs it never reads are one zero each, broadcast
        // (a view: nothing of their size is allocated or written).
        let device = memory.device();
        let zeros = |dims: [usize; 4]| Tensor::<4>::zeros([1, 1, 1, 1], &device).expand(dims);

        // Dense future of every context agent (a training loss only).
        let dense_future = if self.serving {
            zeros([b, a, FUTURE_STEPS, 2])
        } else {
            let agent_tokens = memory.clone().narrow(1, 0, a);
            let dense_future = linear_rows(&self.dense_head.hidden, agent_tokens);
            linear_rows(&self.dense_head.output, relu(dense_future)).reshape([
                b,
                a,
                FUTURE_STEPS,
                2,
            ])
        };

        let l = config.l;
        let Selection {
            logits: selector_logits,
            selected,
        } = selection;
        let flat = selected.clone().reshape([b * l]);
        let mut x = shared
            .queries
            .clone()
            .select(0, flat.clone())
            .reshape([b, l, d]);
        // Each target's own (lane-aligned) intentions, where given; for Frenet modes also
        // the reference line of each selected intention, and the travel along it and the
        // offset from it that each layer refines.
        let served_rows = intentions.as_mut().and_then(|own| own.rows.take());
        let (intention_paths, mut frenet) = match intentions {
            Some(own) => {
                // Served intentions carry their Frenet state as rows (below) instead.
                let frenet =
                    (config.path_form == PathForm::Frenet && served_rows.is_none()).then(|| {
                        let m = own.reference.dims()[2];
                        (
                            own.reference.clone().reshape([b * l, m, 2]),
                            own.travel.clone().reshape([b * l, FUTURE_STEPS]),
                            own.lateral.clone().reshape([b * l, FUTURE_STEPS]),
                        )
                    });
                (own.paths.clone(), frenet)
            }
            None => (
                shared
                    .paths
                    .clone()
                    .select(0, flat)
                    .reshape([b, l, FUTURE_STEPS, 2]),
                None,
            ),
        };
        let mut path = intention_paths.clone();
        // Serving refines the Frenet modes on the CPU (the same formulas): from the served
        // intentions' rows wherever they are given, or from the tensors read back.
        let mut frenet_rows = match (served_rows, self.serving, &frenet) {
            (Some(rows), _, _) if config.path_form == PathForm::Frenet => Some(rows),
            (_, true, Some((reference, travel, lateral))) => crate::basis::FrenetRows::read(
                reference.clone(),
                REFERENCE_SPACING_M * POSITION_SCALE,
                travel.clone(),
                lateral.clone(),
            ),
            _ => None,
        };

        // Serving reads only the means and scores: every layer shares one pair of zero
        // spreads, broadcast views as above.
        let serving_spread = self.serving.then(|| {
            (
                zeros([b, l, FUTURE_STEPS, 2]),
                Tensor::<3>::zeros([1, 1, 1], &device).expand([b, l, FUTURE_STEPS]),
            )
        });
        // Serving may run only the first layers (`ModelConfig::for_serving`); training
        // runs them all.
        let run = config.decoder_layers.min(self.decoder.len());
        let mut layers = Vec::with_capacity(run);
        for (layer, head) in self.decoder.iter().zip(&self.heads).take(run) {
            let endpoint = path
                .clone()
                .narrow(2, FUTURE_STEPS - 1, 1)
                .reshape([b, l, 2]);
            let qpos =
                self.query_pos
                    .forward(sine_encoding(endpoint, ENDPOINT_BANDS, PE_MAX_WAVELENGTH));
            x = layer.forward(x, qpos, memory.clone(), invalid.clone(), config.dropout);
            let path_dim = config.head_path_dim();
            let out = if self.serving {
                path_and_score(head, x.clone(), path_dim)
            } else {
                linear_rows(head, x.clone())
            };
            let head_path = out
                .clone()
                .narrow(2, 0, path_dim)
                .reshape([b * l, path_dim]);
            let refined = match frenet_rows.as_mut() {
                Some(rows) => rows.refine(head_path.clone(), config.path_basis),
                None => None,
            };
            // `frenet` is only ever set for Frenet modes (and none for served intentions,
            // whose state is in their rows).
            let mu = match (config.path_form, config.path_basis, frenet.take(), refined) {
                (PathForm::Frenet, _, state, Some(mu)) => {
                    frenet = state;
                    mu.reshape([b, l, FUTURE_STEPS, 2])
                }
                (PathForm::Kinematic, degree, _, _) => {
                    crate::basis::kinematic_paths(head_path, degree).reshape([
                        b,
                        l,
                        FUTURE_STEPS,
                        2,
                    ])
                }
                (PathForm::Frenet, degree, Some((reference, travel, lateral)), _) => {
                    let (travel, lateral) =
                        crate::basis::frenet_refine(head_path, degree, travel, lateral);
                    let mu = crate::basis::frenet_points(
                        reference.clone(),
                        REFERENCE_SPACING_M * POSITION_SCALE,
                        travel.clone(),
                        lateral.clone(),
                    );
                    frenet = Some((reference, travel.detach(), lateral.detach()));
                    mu.reshape([b, l, FUTURE_STEPS, 2])
                }
                // Without reference lines (a batch built without intentions), Frenet
                // modes refine the path as kinematic residuals do.
                (PathForm::KinematicResidual | PathForm::Frenet, degree, _, _) => {
                    crate::basis::kinematic_residual_paths(
                        head_path,
                        degree,
                        path.reshape([b * l, FUTURE_STEPS, 2]),
                    )
                    .reshape([b, l, FUTURE_STEPS, 2])
                }
                (PathForm::Residual, 0, _, _) => path + head_path.reshape([b, l, FUTURE_STEPS, 2]),
                (PathForm::Residual, degree, _, _) => {
                    path + crate::basis::paths_from_coefficients(head_path, degree).reshape([
                        b,
                        l,
                        FUTURE_STEPS,
                        2,
                    ])
                }
            };
            let (log_sigma, rho, scores) = if let Some((log_sigma, rho)) = &serving_spread {
                (
                    log_sigma.clone(),
                    rho.clone(),
                    out.narrow(2, path_dim, 1).reshape([b, l]),
                )
            } else {
                let spread = out
                    .clone()
                    .narrow(2, path_dim, (GMM_PARAMS - 2) * FUTURE_STEPS)
                    .reshape([b, l, FUTURE_STEPS, GMM_PARAMS - 2]);
                let scores = out
                    .narrow(2, path_dim + (GMM_PARAMS - 2) * FUTURE_STEPS, 1)
                    .reshape([b, l]);
                let log_sigma = spread.clone().narrow(3, 0, 2).clamp(-6.0, 3.0);
                let rho = spread
                    .narrow(3, 2, 1)
                    .reshape([b, l, FUTURE_STEPS])
                    .tanh()
                    .mul_scalar(0.95);
                (log_sigma, rho, scores)
            };
            path = mu.clone().detach();
            layers.push(LayerPrediction {
                mu,
                log_sigma,
                rho,
                scores,
            });
        }
        ModelOutput {
            layers,
            selector_logits,
            selected,
            intention_paths,
            dense_future,
        }
    }
}

/// The path part (`path_dim` wide) and the score (its last output) of a decoder head
/// over `x [B, L, d]`, as `[B, L, path_dim + 1]`: the head's other outputs (log sigma and
/// rho of the GMM) are not computed.
fn path_and_score(head: &Linear, x: Tensor<3>, path_dim: usize) -> Tensor<3> {
    let [b, l, d] = x.dims();
    let weight = head.weight.val();
    let outputs = weight.dims()[1];
    let weight = Tensor::cat(
        vec![
            weight.clone().narrow(1, 0, path_dim),
            weight.narrow(1, outputs - 1, 1),
        ],
        1,
    );
    let mut y = x.reshape([b * l, d]).matmul(weight);
    if let Some(bias) = &head.bias {
        let bias = bias.val();
        let bias = Tensor::cat(
            vec![
                bias.clone().narrow(0, 0, path_dim),
                bias.narrow(0, outputs - 1, 1),
            ],
            0,
        );
        y = y + bias.reshape([1, path_dim + 1]);
    }
    y.reshape([b, l, path_dim + 1])
}

/// k-means (k-means++ seeding, then `iterations` Lloyd steps) of ground-truth endpoints
/// (agent frame, metres): the intentions of the MTR-style baseline. Returns `k` centres
/// (repeating points when there are fewer distinct endpoints than `k`).
pub fn kmeans_endpoints(
    endpoints: &[[f32; 2]],
    k: usize,
    iterations: usize,
    seed: u64,
) -> Vec<[f32; 2]> {
    use rand::{Rng, SeedableRng};
    if endpoints.is_empty() || k == 0 {
        return Vec::new();
    }
    let d2 = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut centres = vec![endpoints[rng.random_range(0..endpoints.len())]];
    let mut nearest: Vec<f32> = endpoints.iter().map(|&p| d2(p, centres[0])).collect();
    while centres.len() < k {
        let total: f32 = nearest.iter().sum();
        let next = if total > 0.0 {
            let mut pick = rng.random_range(0.0..total);
            nearest
                .iter()
                .position(|&w| {
                    pick -= w;
                    pick <= 0.0
                })
                .unwrap_or(endpoints.len() - 1)
        } else {
            rng.random_range(0..endpoints.len())
        };
        let c = endpoints[next];
        centres.push(c);
        for (n, &p) in nearest.iter_mut().zip(endpoints) {
            *n = n.min(d2(p, c));
        }
    }
    for _ in 0..iterations {
        let mut sums = vec![[0.0f64; 3]; k];
        for &p in endpoints {
            let (best, _) = centres
                .iter()
                .enumerate()
                .map(|(i, &c)| (i, d2(p, c)))
                .fold((0, f32::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
            sums[best][0] += p[0] as f64;
            sums[best][1] += p[1] as f64;
            sums[best][2] += 1.0;
        }
        for (c, s) in centres.iter_mut().zip(&sums) {
            if s[2] > 0.0 {
                *c = [(s[0] / s[2]) as f32, (s[1] / s[2]) as f32];
            }
        }
    }
    centres
}

impl LampModel {
    /// Sets the MTR-style intentions to `anchors` (agent frame, metres; `k` of them), e.g.
    /// from [`kmeans_endpoints`]. Returns the model unchanged and `false` for a LAMP model
    /// or a wrong count.
    pub fn with_anchors(mut self, anchors: &[[f32; 2]]) -> (LampModel, bool) {
        let k = self.config.k;
        let Some(param) = self.anchors.take() else {
            return (self, false);
        };
        if anchors.len() != k {
            self.anchors = Some(param);
            return (self, false);
        }
        let values: Vec<f32> = anchors
            .iter()
            .flat_map(|a| [a[0] * POSITION_SCALE, a[1] * POSITION_SCALE])
            .collect();
        let device = param.val().device();
        let tensor = Tensor::<2>::from_data(TensorData::new(values, [k, 2]), &device);
        self.anchors = Some(param.map(|_| tensor));
        (self, true)
    }
}

/// The modes of one target read back from a forward pass: agent frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetModes {
    /// `L` paths of 60 points, metres, agent frame.
    pub paths: Vec<[[f32; 2]; FUTURE_STEPS]>,
    /// Softmax of the scores over the L modes.
    pub probs: Vec<f32>,
    /// Per mode, whether its intention follows a reachable route
    /// ([`crate::features::TargetIntentions::on_route`]); empty where the intentions are
    /// not the target's own.
    pub on_route: Vec<bool>,
}

/// Why the model output could not be read.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// The tensor data could not be read back as f32.
    #[error("model output {what} could not be read: {reason}")]
    Read {
        /// Which output.
        what: &'static str,
        /// What burn said.
        reason: String,
    },
    /// The model produced a non-finite number.
    #[error("model output {what} holds a non-finite value for target {target}")]
    NonFinite {
        /// Which output.
        what: &'static str,
        /// Target index in the batch.
        target: usize,
    },
}

impl ModelOutput {
    /// The final layer's modes of every target, metres in the agent frame; the first
    /// target with a non-finite output fails them all (training wants that). Serving
    /// uses [`ModelOutput::final_modes_each`].
    pub fn final_modes(&self) -> Result<Vec<TargetModes>, OutputError> {
        self.final_modes_each()?.into_iter().collect()
    }

    /// The final layer's modes of each target on its own: a target whose output holds a
    /// non-finite number is an error for that target alone. The outer error is an output
    /// that could not be read at all.
    pub fn final_modes_each(&self) -> Result<Vec<Result<TargetModes, OutputError>>, OutputError> {
        let Some(last) = self.layers.last() else {
            return Ok(Vec::new());
        };
        let [b, l, t, _] = last.mu.dims();
        let mu = last
            .mu
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| OutputError::Read {
                what: "mu",
                reason: format!("{e:?}"),
            })?;
        let probs = burn::tensor::activation::softmax(last.scores.clone(), 1)
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| OutputError::Read {
                what: "scores",
                reason: format!("{e:?}"),
            })?;
        let mut out = Vec::with_capacity(b);
        for target in 0..b {
            out.push(read_target(&mu, &probs, target, l, t));
        }
        Ok(out)
    }
}

/// The modes of one target from the read-back `mu` `[B, L, T, 2]` and `probs` `[B, L]`.
fn read_target(
    mu: &[f32],
    probs: &[f32],
    target: usize,
    l: usize,
    t: usize,
) -> Result<TargetModes, OutputError> {
    let mut paths = Vec::with_capacity(l);
    for mode in 0..l {
        let mut path = [[0.0f32; 2]; FUTURE_STEPS];
        for (step, p) in path.iter_mut().enumerate().take(t) {
            let i = ((target * l + mode) * t + step) * 2;
            *p = [mu[i] / POSITION_SCALE, mu[i + 1] / POSITION_SCALE];
        }
        if path.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return Err(OutputError::NonFinite { what: "mu", target });
        }
        paths.push(path);
    }
    let p = probs[target * l..(target + 1) * l].to_vec();
    if p.iter().any(|v| !v.is_finite()) {
        return Err(OutputError::NonFinite {
            what: "scores",
            target,
        });
    }
    Ok(TargetModes {
        paths,
        probs: p,
        on_route: Vec::new(),
    })
}

/// The selector's top `l` intentions of each row of `logits` `[B, K]`, taken greedily by
/// decreasing logit and skipping an intention whose primitive endpoint (`endpoints`
/// `[K, 2]`) lies within `spacing` of one already taken; when fewer than `l` are that far
/// apart, the most likely skipped ones fill the rest. Returns `[B, l]` indices.
fn spaced_top(logits: Tensor<2>, endpoints: Tensor<2>, l: usize, spacing: f32) -> Tensor<2, Int> {
    let [b, k] = logits.dims();
    let device = logits.device();
    let scores = logits.into_data().try_to_vec::<f32>().unwrap_or_default();
    let ends = endpoints
        .into_data()
        .try_to_vec::<f32>()
        .unwrap_or_default();
    let mut out: Vec<i64> = Vec::with_capacity(b * l);
    for row in 0..b {
        let s = scores.get(row * k..(row + 1) * k).unwrap_or(&[]);
        let mut order: Vec<usize> = (0..s.len()).collect();
        order.sort_by(|&x, &y| s[y].total_cmp(&s[x]).then(x.cmp(&y)));
        let end = |i: usize| {
            [
                ends.get(2 * i).copied().unwrap_or(0.0),
                ends.get(2 * i + 1).copied().unwrap_or(0.0),
            ]
        };
        let mut taken: Vec<usize> = Vec::with_capacity(l);
        let mut skipped: Vec<usize> = Vec::new();
        let best = order.first().map_or(0.0, |&i| s[i]);
        for &i in &order {
            if taken.len() == l {
                break;
            }
            // Only intentions the selector finds about as likely as its best (within a
            // factor of ten) are taken for being far from the others.
            if s[i] < best - std::f32::consts::LN_10 {
                skipped.push(i);
                continue;
            }
            let e = end(i);
            let near = taken.iter().any(|&j| {
                let f = end(j);
                crate::fast_math::length(e[0] - f[0], e[1] - f[1]) < spacing
            });
            if near { skipped.push(i) } else { taken.push(i) }
        }
        skipped.sort_by(|&x, &y| s[y].total_cmp(&s[x]).then(x.cmp(&y)));
        taken.extend(skipped.into_iter().take(l - taken.len()));
        taken.resize(l, 0);
        out.extend(taken.iter().map(|&i| i as i64));
    }
    Tensor::<2, Int>::from_data(TensorData::new(out, [b, l]), &device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::tests::straight_road_scene;
    use crate::features::{batch_tensors, featurise_target};

    fn check_shapes(config: &ModelConfig, targets: usize) {
        let device = Device::flex();
        let model = LampModel::new(config, &device);
        let (scene, map) = straight_road_scene(targets.max(2));
        let feats: Vec<_> = (0..targets)
            .map(|i| featurise_target(config, &scene, i, &map).unwrap())
            .collect();
        let batch = batch_tensors(config, &feats, &device);
        let (a, p, n) = (config.n_agents_ctx, config.n_polylines, config.n_points);
        assert_eq!(
            batch.agents.dims(),
            [targets, a, config.history_len(), AGENT_STEP_FEATURES]
        );
        assert_eq!(batch.map.dims(), [targets, p, n, MAP_POINT_FEATURES]);
        let agent_tokens = model
            .agent_encoder
            .forward(batch.agents.clone(), batch.agent_step_valid.clone());
        assert_eq!(agent_tokens.dims(), [targets, a, config.d_model]);
        let map_tokens = model
            .map_encoder
            .forward(batch.map.clone(), batch.map_point_valid.clone());
        assert_eq!(map_tokens.dims(), [targets, p, config.d_model]);
        let (memory, invalid) = model.encode(&batch);
        assert_eq!(memory.dims(), [targets, a + p, config.d_model]);
        assert_eq!(invalid.dims(), [targets, a + p]);
        let (q, paths) = model.intention_queries();
        assert_eq!(q.dims(), [config.k, config.d_model]);
        assert_eq!(paths.dims(), [config.k, FUTURE_STEPS, 2]);
        let out = model.forward(&batch);
        assert_eq!(out.layers.len(), config.decoder_layers);
        for layer in &out.layers {
            assert_eq!(layer.mu.dims(), [targets, config.l, FUTURE_STEPS, 2]);
            assert_eq!(layer.log_sigma.dims(), [targets, config.l, FUTURE_STEPS, 2]);
            assert_eq!(layer.rho.dims(), [targets, config.l, FUTURE_STEPS]);
            assert_eq!(layer.scores.dims(), [targets, config.l]);
        }
        assert_eq!(out.selected.dims(), [targets, config.l]);
        assert_eq!(out.dense_future.dims(), [targets, a, FUTURE_STEPS, 2]);
        // Served, the same means and scores; the outputs serving never reads keep their
        // shapes and are zero.
        let mut served = model.clone().valid();
        served.serving = true;
        let out_served = served.forward(&batch);
        let worst = |x: Tensor<3>, y: Tensor<3>| (x - y).abs().max().into_scalar::<f32>();
        let zero = |x: Tensor<3>| x.abs().max().into_scalar::<f32>() == 0.0;
        for (layer, served) in out.layers.iter().zip(&out_served.layers) {
            let flat = |x: &Tensor<4>| x.clone().reshape([targets * config.l, FUTURE_STEPS, 2]);
            assert!(worst(flat(&layer.mu), flat(&served.mu)) < 1e-4);
            assert!(
                worst(
                    layer.scores.clone().unsqueeze(),
                    served.scores.clone().unsqueeze()
                ) < 1e-4
            );
            assert_eq!(
                served.log_sigma.dims(),
                [targets, config.l, FUTURE_STEPS, 2]
            );
            assert_eq!(served.rho.dims(), [targets, config.l, FUTURE_STEPS]);
            assert!(zero(flat(&served.log_sigma)) && zero(served.rho.clone()));
        }
        assert_eq!(
            out_served.dense_future.dims(),
            [targets, a, FUTURE_STEPS, 2]
        );
        assert!(zero(out_served.dense_future.reshape([
            targets * a,
            FUTURE_STEPS,
            2
        ])));
        // Served with its first decoder layer alone: that layer's prediction, the rest
        // not run.
        let mut first_only = served.clone();
        first_only.config = ModelConfig {
            serving_decoder_layers: 1,
            ..config.clone()
        }
        .for_serving();
        let out_first = first_only.forward(&batch);
        assert_eq!(out_first.layers.len(), 1);
        let flat = |x: &Tensor<4>| x.clone().reshape([targets * config.l, FUTURE_STEPS, 2]);
        assert!(worst(flat(&out.layers[0].mu), flat(&out_first.layers[0].mu)) < 1e-4);
        match config.intention {
            IntentionKind::Lamp => {
                assert_eq!(
                    out.selector_logits.as_ref().map(|t| t.dims()),
                    Some([targets, config.k])
                )
            }
            IntentionKind::Mtr => assert!(out.selector_logits.is_none()),
        }
        let modes = out.final_modes().unwrap();
        assert_eq!(modes.len(), targets);
        for m in &modes {
            assert_eq!(m.paths.len(), config.l);
            let sum: f32 = m.probs.iter().sum();
            assert!((sum - 1.0).abs() < 1e-4, "{sum}");
        }
    }

    #[test]
    fn a_non_finite_output_fails_only_its_target() {
        let config = ModelConfig::lamp_s();
        let device = Device::flex();
        let model = LampModel::new(&config, &device);
        let (scene, map) = straight_road_scene(3);
        let feats: Vec<_> = (0..3)
            .map(|i| featurise_target(&config, &scene, i, &map).unwrap())
            .collect();
        let mut out = model.forward(&batch_tensors(&config, &feats, &device));
        let last = out.layers.last_mut().unwrap();
        let dims = last.mu.dims();
        let mut mu = last.mu.clone().into_data().try_to_vec::<f32>().unwrap();
        // One point of target 1's third mode is NaN.
        mu[((config.l + 2) * FUTURE_STEPS + 30) * 2] = f32::NAN;
        last.mu = Tensor::<4>::from_data(TensorData::new(mu, dims), &device);
        let each = out.final_modes_each().unwrap();
        assert_eq!(each.len(), 3);
        assert!(each[0].is_ok() && each[2].is_ok());
        assert!(matches!(
            each[1],
            Err(OutputError::NonFinite {
                what: "mu",
                target: 1
            })
        ));
        assert!(out.final_modes().is_err());
    }

    #[test]
    fn shapes_through_every_block_lamp_s() {
        check_shapes(&ModelConfig::lamp_s(), 3);
    }

    #[test]
    fn shapes_through_every_block_mtr_s() {
        check_shapes(&ModelConfig::mtr_s(), 2);
    }

    /// Largest distance (scaled units) of a 60-point sequence from the span of the
    /// Bernstein basis of `degree`: least squares by the normal equations, in f64.
    fn distance_from_basis_span(y: &[f64], degree: usize) -> f64 {
        let b: Vec<f64> = crate::basis::bernstein_values(degree)
            .into_iter()
            .map(f64::from)
            .collect();
        let row = |j: usize| &b[j * FUTURE_STEPS..(j + 1) * FUTURE_STEPS];
        let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, c)| a * c).sum::<f64>();
        // Augmented normal equations [B B^T | B y], Gauss-Jordan with partial pivoting.
        let mut m: Vec<Vec<f64>> = (0..degree)
            .map(|i| {
                let mut r: Vec<f64> = (0..degree).map(|j| dot(row(i), row(j))).collect();
                r.push(dot(row(i), y));
                r
            })
            .collect();
        for c in 0..degree {
            let p = (c..degree)
                .max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))
                .unwrap();
            m.swap(c, p);
            let pivot = m[c].clone();
            for (r, row) in m.iter_mut().enumerate() {
                if r != c {
                    let f = row[c] / pivot[c];
                    for (x, p) in row.iter_mut().zip(&pivot).skip(c) {
                        *x -= f * p;
                    }
                }
            }
        }
        let coef: Vec<f64> = (0..degree).map(|i| m[i][degree] / m[i][i]).collect();
        (0..FUTURE_STEPS)
            .map(|s| {
                let fit: f64 = (0..degree).map(|j| coef[j] * row(j)[s]).sum();
                (y[s] - fit).abs()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn every_decoded_path_lies_in_the_span_of_the_path_basis() {
        for mut config in [ModelConfig::lamp_s(), ModelConfig::mtr_s()] {
            config.path_form = PathForm::Residual;
            let degree = config.path_basis;
            assert!(degree > 0, "{} has a path basis", config.name);
            let device = Device::flex();
            let model = LampModel::new(&config, &device);
            let (scene, map) = straight_road_scene(3);
            let feats: Vec<_> = (0..2)
                .map(|i| featurise_target(&config, &scene, i, &map).unwrap())
                .collect();
            let out = model.forward(&batch_tensors(&config, &feats, &device));
            let (_, paths) = model.intention_queries();
            let mut sequences = vec![paths.into_data().try_to_vec::<f32>().unwrap()];
            for layer in &out.layers {
                sequences.push(layer.mu.clone().into_data().try_to_vec::<f32>().unwrap());
            }
            let mut scale = 0.0f64;
            let mut worst = 0.0f64;
            for values in &sequences {
                for path in values.chunks(FUTURE_STEPS * 2) {
                    for c in 0..2 {
                        let y: Vec<f64> =
                            path.iter().skip(c).step_by(2).map(|&v| v as f64).collect();
                        scale = y.iter().fold(scale, |a, v| a.max(v.abs()));
                        worst = worst.max(distance_from_basis_span(&y, degree));
                    }
                }
            }
            assert!(scale > 1e-3, "{}: paths are not all zero", config.name);
            assert!(
                worst < 1e-3 * scale.max(1.0),
                "{}: a path is {worst} off the span (scale {scale})",
                config.name
            );
            // Without the basis the same check fails: per-step outputs are not smooth.
            let mut per_step = config.clone();
            per_step.path_basis = 0;
            let model = LampModel::new(&per_step, &device);
            let out = model.forward(&batch_tensors(&per_step, &feats, &device));
            let mu = out.layers[0]
                .mu
                .clone()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let y: Vec<f64> = mu
                .iter()
                .step_by(2)
                .take(FUTURE_STEPS)
                .map(|&v| v as f64)
                .collect();
            assert!(distance_from_basis_span(&y, degree) > 1e-3);
        }
    }

    #[test]
    fn kinematic_modes_never_turn_back_from_one_step_to_the_next() {
        for mut config in [ModelConfig::lamp_s(), ModelConfig::mtr_s()] {
            config.path_form = PathForm::Kinematic;
            let device = Device::flex();
            let model = LampModel::new(&config, &device);
            let (scene, map) = straight_road_scene(3);
            let feats: Vec<_> = (0..3)
                .map(|i| featurise_target(&config, &scene, i, &map).unwrap())
                .collect();
            let out = model.forward(&batch_tensors(&config, &feats, &device));
            for layer in &out.layers {
                let mu = layer.mu.clone().into_data().try_to_vec::<f32>().unwrap();
                for path in mu.chunks(FUTURE_STEPS * 2) {
                    let mut prev = [0.0f32; 2];
                    let mut prev_step: Option<[f32; 2]> = None;
                    for p in path.chunks(2) {
                        let step = [p[0] - prev[0], p[1] - prev[1]];
                        if let Some(q) = prev_step {
                            assert!(
                                step[0] * q[0] + step[1] * q[1] >= 0.0,
                                "{q:?} then {step:?}"
                            );
                        }
                        prev_step = Some(step);
                        prev = [p[0], p[1]];
                    }
                    // The first step goes along the agent's heading (+x), never back.
                    assert!(path[0] >= 0.0 && path[1].abs() <= path[0].abs() * 0.5 + 1e-6);
                }
            }
        }
    }

    #[test]
    fn paper_size_builds_and_runs_a_forward_pass() {
        check_shapes(&ModelConfig::paper(), 1);
    }

    #[test]
    fn selected_intentions_are_the_top_l_of_the_selector() {
        // The paper's plain top L (lamp-s spaces them: `spaced_top`).
        let config = ModelConfig {
            selection_spacing: 0.0,
            ..ModelConfig::lamp_s()
        };
        let device = Device::flex();
        let model = LampModel::new(&config, &device);
        let (scene, map) = straight_road_scene(2);
        let feats = vec![featurise_target(&config, &scene, 0, &map).unwrap()];
        let out = model.forward(&batch_tensors(&config, &feats, &device));
        let logits = out
            .selector_logits
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let selected = out.selected.into_data().iter::<i64>().collect::<Vec<i64>>();
        let threshold = selected
            .iter()
            .map(|&i| logits[i as usize])
            .fold(f32::INFINITY, f32::min);
        let above = logits.iter().filter(|&&v| v > threshold).count();
        assert!(
            above < config.l,
            "{above} logits above the smallest selected one"
        );
        let mut unique = selected.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), config.l);
    }

    #[test]
    fn spaced_selection_skips_near_copies_and_unlikely_intentions() {
        let device = Device::flex();
        // Intentions 0-2 end within 1 m of each other; 3 ends 20 m away; 4 is far too but
        // ten times less likely than the best; 5 is a copy of 3.
        let ends = [
            [10.0, 0.0],
            [10.5, 0.0],
            [11.0, 0.0],
            [30.0, 0.0],
            [0.0, 40.0],
            [30.2, 0.0],
        ];
        let endpoints = Tensor::<2>::from_data(
            TensorData::new(ends.iter().flatten().copied().collect::<Vec<f32>>(), [6, 2]),
            &device,
        );
        let logits = Tensor::<2>::from_data(
            TensorData::new(vec![5.0f32, 4.9, 4.8, 4.5, 2.0, 4.4], [1, 6]),
            &device,
        );
        let pick = |l: usize| {
            spaced_top(logits.clone(), endpoints.clone(), l, 5.0)
                .into_data()
                .iter::<i64>()
                .collect::<Vec<i64>>()
        };
        // 0 and 3 are far apart; the rest fill by logit, the unlikely 4 last.
        assert_eq!(pick(2), vec![0, 3]);
        assert_eq!(pick(6), vec![0, 3, 1, 2, 5, 4]);
    }

    #[test]
    fn kmeans_finds_endpoint_clusters_and_sets_mtr_anchors() {
        let mut endpoints = Vec::new();
        for i in 0..90 {
            let jitter = (i % 9) as f32 * 0.1;
            let centre = [[40.0, 0.0], [20.0, 20.0], [5.0, -15.0]][i % 3];
            endpoints.push([centre[0] + jitter, centre[1] - jitter]);
        }
        let mut centres = kmeans_endpoints(&endpoints, 3, 10, 1);
        centres.sort_by(|a, b| a[0].total_cmp(&b[0]));
        // The cluster means, computed from the points: clusters 2, 1, 0 by x.
        let mean = |c: usize| {
            let pts: Vec<_> = endpoints.iter().skip(c).step_by(3).collect();
            let n = pts.len() as f32;
            [
                pts.iter().map(|p| p[0]).sum::<f32>() / n,
                pts.iter().map(|p| p[1]).sum::<f32>() / n,
            ]
        };
        for (c, e) in centres.iter().zip([mean(2), mean(1), mean(0)]) {
            assert!(
                (c[0] - e[0]).abs() < 1e-3 && (c[1] - e[1]).abs() < 1e-3,
                "{c:?} vs {e:?}"
            );
        }
        let config = ModelConfig::mtr_s();
        let anchors = kmeans_endpoints(&endpoints, config.k, 5, 2);
        assert_eq!(anchors.len(), config.k);
        let model = LampModel::new(&config, &Device::flex());
        let (model, set) = model.with_anchors(&anchors);
        assert!(set);
        let (_, paths) = model.intention_queries();
        let end = paths.narrow(1, FUTURE_STEPS - 1, 1).reshape([config.k * 2]);
        let end = end.into_data().iter::<f32>().collect::<Vec<f32>>();
        assert!((end[0] / POSITION_SCALE - anchors[0][0]).abs() < 1e-3);
        let lamp = LampModel::new(&ModelConfig::lamp_s(), &Device::flex());
        assert!(!lamp.with_anchors(&anchors).1);
    }
}

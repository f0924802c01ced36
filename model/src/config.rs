//! The model configuration: every size and loss weight of LAMP and its MTR-style baseline,
//! read from TOML (`configs/lamp-s.toml`, `configs/mtr-s.toml`, `configs/paper.toml`).

use serde::{Deserialize, Serialize};

use lamp_shared::limits::{FUTURE_STEPS, HISTORY_STEPS, MODES};

/// Features per agent history step (see [`crate::features`]).
pub const AGENT_STEP_FEATURES: usize = 16;
/// Features per map polyline point (see [`crate::features`]).
pub const MAP_POINT_FEATURES: usize = 8;
/// Features of the pose of one token in another's frame: x, y (scaled), cos and sin of
/// the heading difference, distance (scaled) (see [`crate::scene`]).
pub const RELPOSE_FEATURES: usize = 5;
/// Frequency bands of the sinusoidal encoding of a path endpoint (an intention's, and each
/// decoder layer's query position): `4 *` this many features (see [`crate::nn::sine_encoding`]).
pub const ENDPOINT_BANDS: usize = 8;
/// Parameters of the GMM head per future step: mu_x, mu_y, log sigma_x, log sigma_y, rho.
pub const GMM_PARAMS: usize = 5;

/// Which vector quantizer the motion-primitive autoencoder uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QuantizerKind {
    /// Noise-substitution vector quantization (the paper's choice).
    Nsvq,
    /// Plain VQ-VAE: straight-through estimator with a commitment loss.
    Vq,
    /// Finite scalar quantization: a fixed grid, `fsq_levels` per dimension.
    Fsq,
}

/// How the decoder's head turns into the paths of the modes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PathForm {
    /// Each layer adds a residual (Bernstein positions, or 60 free points without a
    /// basis) to the intention's path or the previous layer's.
    #[default]
    Residual,
    /// Each layer predicts a non-negative speed profile and a heading profile
    /// (Bernstein polynomials, [`crate::basis::kinematic_paths`]), integrated from "now".
    Kinematic,
    /// Each layer refines the speed and the heading of the intention's path or the
    /// previous layer's ([`crate::basis::kinematic_residual_paths`]): zero output follows
    /// that path, and the path never jumps sideways.
    #[serde(rename = "kinematic_residual")]
    KinematicResidual,
    /// Each layer refines the speed along the intention's reference line and the offset
    /// from it (a Frenet frame: [`crate::basis::frenet_refine`]), so that a mode following
    /// a lane-aligned intention turns where the lane turns whatever its speed. Needs
    /// `align_intentions` (a departure from the paper).
    Frenet,
}

/// Which mode of a target the stage-2 loss trains towards its ground truth (the
/// positive mode: its GMM likelihood and the score cross-entropy).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PositiveMode {
    /// In each decoder layer, the mode whose predicted path is nearest the ground truth
    /// (mean distance over observed steps): winner takes all, so the other modes are
    /// free to drift from their intentions.
    #[default]
    Predicted,
    /// The mode whose intention (primitive or anchor) ends nearest the ground truth's
    /// last observed point, the same in every layer, as MTR assigns it: each mode learns
    /// the futures of its own intention, so the modes stay where the intentions are.
    Intention,
}

/// Where the intention queries come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntentionKind {
    /// LAMP: one query per motion primitive, a selector keeps the top L.
    Lamp,
    /// MTR-style: one query per k-means endpoint, all of them decoded, no selector.
    Mtr,
}

/// How the backbone encodes a scene for its targets.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// Each target encodes its own agent-centric copy of the scene (MTR, lamp-s): the
    /// cost of the encoder grows with the number of targets.
    #[default]
    Target,
    /// The scene is encoded once for all targets (HPTR, SIMPL, QCNet): every agent and
    /// map polyline in its own local frame, attention between the `scene_neighbours`
    /// nearest tokens through their relative pose; each target's decoder reads its
    /// context tokens with their pose in the target's frame ([`crate::scene`]).
    Scene,
}

/// Every size and weight of the model; see DESIGN.md section 6.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Short name that starts the model id, e.g. `lamp-s` (at most 16 ASCII bytes).
    pub name: String,
    /// Width d of every token.
    pub d_model: usize,
    /// Attention heads (divides `d_model`).
    pub heads: usize,
    /// Hidden width of the feed-forward blocks.
    pub ffn_dim: usize,
    /// Transformer encoder layers over agent and map tokens.
    pub encoder_layers: usize,
    /// Decoder layers (each refines the paths).
    pub decoder_layers: usize,
    /// Decoder layers run in serving, the first of them (0: all, as in the paper). Every
    /// layer is trained to predict (the loss sums over them), so serving may stop after
    /// the first ones and answer with the last of those: the per-target cost of a scene
    /// falls by about the share of the layers left out.
    #[serde(default)]
    pub serving_decoder_layers: usize,
    /// Hidden width of the PointNet polyline encoders.
    pub polyline_hidden: usize,
    /// Agents in a target's context, the target included (slot 0).
    pub n_agents_ctx: usize,
    /// Agents in a target's context in serving (0: `n_agents_ctx`, as trained). Attention
    /// takes a context of any size, so a model may serve with a wider one than it was
    /// trained with.
    #[serde(default)]
    pub serving_agents_ctx: usize,
    /// Every how many history steps the model sees (1: all 50; 2: 25 steps ending now).
    #[serde(default = "default_history_stride")]
    pub history_stride: usize,
    /// Map polylines in a target's context.
    pub n_polylines: usize,
    /// Map polylines in a target's context in serving (0: `n_polylines`, as trained), as
    /// [`ModelConfig::serving_agents_ctx`] for agents.
    #[serde(default)]
    pub serving_polylines: usize,
    /// Points per map polyline.
    pub n_points: usize,
    /// Spacing of the resampled map polyline points, metres.
    pub polyline_spacing: f32,
    /// Radius around the target in which map polylines are taken, metres.
    pub map_radius: f32,
    /// Radius around the target in which neighbour agents are taken, metres.
    pub agent_radius: f32,
    /// Number of intentions K (codebook size for LAMP, k-means endpoints for MTR).
    pub k: usize,
    /// Intentions L passed to the decoder in training (top-L of the selector; K for MTR).
    pub l: usize,
    /// Intentions decoded in serving, the selector's most likely of them (0: `l`, as in
    /// the paper). At most `l`: the decoder learns from `l` intentions, and the six modes
    /// are then kept from fewer, more likely ones, so fewer near copies crowd them.
    #[serde(default)]
    pub serving_l: usize,
    /// Dimension D_e of the primitive codes.
    pub d_e: usize,
    /// Hidden width of the primitive encoder and decoder MLPs.
    pub primitive_hidden: usize,
    /// Which quantizer the primitive autoencoder uses.
    pub quantizer: QuantizerKind,
    /// Levels per dimension of FSQ (their product is K); unused for other quantizers.
    #[serde(default)]
    pub fsq_levels: Vec<usize>,
    /// Where the intention queries come from.
    pub intention: IntentionKind,
    /// Sharpness alpha of the lane prior P_lane = softmax(-alpha d_k), 1/metres.
    pub alpha: f32,
    /// Margin of the lane prior's reachable-lane budget, metres: the teacher's reachable
    /// lanes are those within speed x 6 s plus this margin along the lanes.
    #[serde(default = "default_reach_margin")]
    pub reach_margin: f32,
    /// Points of each primitive's path the lane prior judges, evenly spaced in time and
    /// the last at the endpoint: d_k is the largest of their distances to the reachable
    /// lanes (1: the endpoint alone, as in the paper).
    #[serde(default = "default_prior_points")]
    pub prior_points: usize,
    /// Hardest braking the lane prior allows, m/s^2: reachable lane points lie at least as
    /// far along the lanes as braking this hard from the current speed takes the agent in
    /// 6 s (0: no lower bound).
    #[serde(default)]
    pub reach_brake: f32,
    /// Least distance between the primitive endpoints of the intentions the selector
    /// passes on, metres: its top L are taken greedily among the intentions at least a
    /// tenth as likely as its best, skipping near copies, then filled by probability
    /// (0: plain top L).
    #[serde(default)]
    pub selection_spacing: f32,
    /// Lane-aligned intention paths (a departure from the paper): each intention's path
    /// (primitive or anchor line) is replaced, target by target, by the reachable route
    /// that fits it best, driven with the intention's own travel along it, where one fits
    /// within [`crate::lane_graph::ALIGN_TOLERANCE_M`] plus a tenth of its length; the
    /// decoder refines from there. Off: every target starts from the same paths.
    #[serde(default)]
    pub align_intentions: bool,
    /// Intentions matched to each target's own speed (a departure from the paper; off by
    /// default): every intention path (primitive or anchor line) is scaled, target by
    /// target, by how the target's current speed compares with the path's own speed over
    /// its first second ([`crate::features::speed_match_factor`]), before lane alignment
    /// and in the lane prior. A primitive is then a pattern of motion relative to the
    /// agent's speed, so one codebook serves a car at 3 m/s and one at 20 m/s, and the
    /// fast traffic a training set holds little of still gets intentions that reach as far
    /// as it goes. With `align_intentions` off (the MTR-style baseline), each target
    /// starts from its own scaled paths, not aligned to lanes. Off: the paths as they are.
    #[serde(default)]
    pub match_speed: bool,
    /// Weight of the intention-selector KL loss.
    pub lambda_is: f32,
    /// Weight of the dense future prediction loss.
    pub lambda_dmp: f32,
    /// Weight of the lane-adherence loss (a departure from the paper; 0: off): the mean
    /// distance (metres) by which the points of every decoded mode but the positive one
    /// lie outside the lanes the target can reach in 6 s accelerating at 2 m/s^2, plus
    /// `reach_margin` ([`crate::loss::lane_adherence`]).
    #[serde(default)]
    pub lambda_lane: f32,
    /// Commitment weight beta of the plain VQ-VAE.
    #[serde(default = "default_vq_beta")]
    pub vq_beta: f32,
    /// Endpoint distance under which NMS suppresses a mode, metres.
    pub nms_threshold: f32,
    /// Weight of the lane-following predictor's modes in the served prediction (a
    /// departure from the paper; 0: off, no lane-following mode). For every road vehicle
    /// with a lane at its pose, the model's six modes (probabilities times `1 - w`) and
    /// lane following's six (times `w`) are pooled and NMS keeps six
    /// ([`crate::nms::mix_modes`]): the map prior's own guess, the agent's speed along
    /// each reachable route, is kept unless a likelier mode of the model ends near it.
    /// Applied where the model serves ([`crate::LampPredictor`]), not in training.
    #[serde(default)]
    pub lane_following_weight: f32,
    /// Weight of the off-route modes (a departure from the paper, serving only; 1: as
    /// decoded). For a lane driver whose intentions are aligned to lanes
    /// (`align_intentions`) and of which at least one fits a reachable route, the
    /// probability of each decoded mode whose intention travels a metre or more and fits
    /// none (it kept its own path, often across the kerb) is multiplied by this before
    /// NMS; at 0 such a mode is served only where too few others are left.
    #[serde(default = "default_off_route_weight")]
    pub off_route_weight: f32,
    /// Route coverage (a departure from the paper, with `lane_following_weight`): after
    /// the mixture, up to this many of lane following's routes that no served mode
    /// covers each take the slot of the most redundant mode
    /// ([`crate::nms::cover_routes`]), so every branch at a junction keeps a mode
    /// while slots last. 0: off. At most `MODES - 1`.
    #[serde(default)]
    pub cover_routes: usize,
    /// Standing hold (a departure from the paper, serving only; 0: off): for a target
    /// slower than this (m/s), the served mode that ends nearest its current position
    /// holds that position for the whole future ([`crate::nms::hold_standing`]; its
    /// probability stays), where it ends within `hold_radius` of it, or wherever it
    /// ends when the target has stayed within `hold_radius` of its position through its
    /// whole observed history ([`crate::nms::stood_still`]). The decoder's "it stays"
    /// mode creeps some decimetres, or is missing; a parked car stays.
    #[serde(default)]
    pub hold_speed: f32,
    /// The standing hold's radius, metres: how near the current position a served mode
    /// must end to be held, and how far a parked target may have strayed from it.
    #[serde(default)]
    pub hold_radius: f32,
    /// Degree of the Bernstein basis that decoded paths (primitives and the residual of
    /// every mode) are built from (see [`crate::basis`]); 0 regresses the 60 points of a
    /// path independently.
    #[serde(default)]
    pub path_basis: usize,
    /// How decoder layers form the modes' paths (`kinematic` needs `path_basis` >= 1).
    #[serde(default)]
    pub path_form: PathForm,
    /// Which mode the stage-2 loss trains towards the ground truth.
    #[serde(default)]
    pub positive_mode: PositiveMode,
    /// How the scene is encoded (`target`: per target, the default; `scene`: once).
    #[serde(default)]
    pub backbone: Backbone,
    /// Scene backbone: tokens each token attends to in the scene encoder (itself and its
    /// nearest others by position).
    #[serde(default = "default_scene_neighbours")]
    pub scene_neighbours: usize,
    /// Scene backbone: most agent tokens among a token's `scene_neighbours` (0: no cap,
    /// the nearest tokens whatever they are). Past the cap, the next nearest map pieces
    /// take the agents' places, so a target in a dense real scene (parked cars in rows)
    /// still sees its lanes as the sparse training scenes taught it to.
    #[serde(default)]
    pub scene_agent_neighbours: usize,
    /// Scene backbone: width of the relative-pose embedding of a pair of tokens.
    #[serde(default = "default_relpose_hidden")]
    pub relpose_hidden: usize,
    /// Scene backbone: most map polylines of a scene (those nearest a target first).
    #[serde(default = "default_scene_polylines")]
    pub scene_polylines: usize,
    /// Scene backbone: layers in which each target's own token attends to all of its
    /// context tokens (their pose in its frame added) before the selector reads it and the
    /// decoder attends to it (0: none, the token as the scene encoder left it, which saw
    /// only its `scene_neighbours` nearest tokens). The per-target backbone's target token
    /// has seen its whole context by then; this gives the scene backbone's the same reach.
    #[serde(default)]
    pub target_context_layers: usize,
    /// Training only: the probability with which each value of a transformer layer's
    /// residual branches (attention and feed-forward outputs, in the encoder, the scene
    /// encoder and the decoder) is dropped while training (the others scaled by
    /// `1 / (1 - dropout)`), as MTR trains (0: none, as the paper's small models and
    /// lamp-s). Serving, validation and evaluation never drop.
    #[serde(default)]
    pub dropout: f32,
}

fn default_scene_neighbours() -> usize {
    16
}

fn default_relpose_hidden() -> usize {
    32
}

fn default_scene_polylines() -> usize {
    384
}

fn default_off_route_weight() -> f32 {
    1.0
}

fn default_vq_beta() -> f32 {
    0.25
}

fn default_prior_points() -> usize {
    1
}

fn default_reach_margin() -> f32 {
    20.0
}

fn default_history_stride() -> usize {
    1
}

/// Why a model configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read model config {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The TOML did not parse into a model config.
    #[error("model config {path} does not parse: {source}")]
    Parse {
        /// The file (or `<string>`).
        path: String,
        /// What the parser said.
        source: Box<toml::de::Error>,
    },
    /// A field has a value the model cannot be built with.
    #[error("model config field `{field}`: {reason}")]
    Invalid {
        /// Which field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

impl ModelConfig {
    /// Whether each target gets its own intentions ([`crate::features::TargetIntentions`]):
    /// aligned to its lanes, matched to its speed, or both.
    pub fn own_intentions(&self) -> bool {
        self.align_intentions || self.match_speed
    }

    /// Parses and checks a config from TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<ModelConfig, ConfigError> {
        let config: ModelConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            source: Box::new(e),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Reads, parses and checks a config file.
    pub fn from_file(path: &std::path::Path) -> Result<ModelConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            source: e,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The config a model serves with: `l` set to the intentions decoded in serving
    /// ([`ModelConfig::serving_l`], where it is set), `decoder_layers` to the layers
    /// run in serving ([`ModelConfig::serving_decoder_layers`], where it is set), and a
    /// target's context to its serving size ([`ModelConfig::serving_agents_ctx`],
    /// [`ModelConfig::serving_polylines`], where they are set).
    pub fn for_serving(&self) -> ModelConfig {
        let mut serving = self.clone();
        if self.serving_agents_ctx != 0 {
            serving.n_agents_ctx = self.serving_agents_ctx;
            serving.serving_agents_ctx = 0;
        }
        if self.serving_polylines != 0 {
            serving.n_polylines = self.serving_polylines;
            serving.serving_polylines = 0;
        }
        if self.serving_l != 0 {
            serving.l = self.serving_l;
            serving.serving_l = 0;
        }
        if self.serving_decoder_layers != 0 {
            serving.decoder_layers = self.serving_decoder_layers;
            serving.serving_decoder_layers = 0;
        }
        serving
    }

    /// The built-in small CPU config (`configs/lamp-s.toml`).
    pub fn lamp_s() -> ModelConfig {
        Self::from_toml_str(LAMP_S_TOML, "configs/lamp-s.toml")
            .unwrap_or_else(|e| unreachable!("the built-in lamp-s config is valid: {e}"))
    }

    /// The built-in MTR-style baseline at the lamp-s size (`configs/mtr-s.toml`).
    pub fn mtr_s() -> ModelConfig {
        Self::from_toml_str(MTR_S_TOML, "configs/mtr-s.toml")
            .unwrap_or_else(|e| unreachable!("the built-in mtr-s config is valid: {e}"))
    }

    /// LAMP on the scene backbone (`configs/lamp-scene.toml`).
    pub fn lamp_scene() -> ModelConfig {
        Self::from_toml_str(LAMP_SCENE_TOML, "configs/lamp-scene.toml")
            .unwrap_or_else(|e| unreachable!("the built-in lamp-scene config is valid: {e}"))
    }

    /// The MTR-style baseline on the scene backbone (`configs/mtr-scene.toml`).
    pub fn mtr_scene() -> ModelConfig {
        Self::from_toml_str(MTR_SCENE_TOML, "configs/mtr-scene.toml")
            .unwrap_or_else(|e| unreachable!("the built-in mtr-scene config is valid: {e}"))
    }

    /// The paper's sizes (`configs/paper.toml`).
    pub fn paper() -> ModelConfig {
        Self::from_toml_str(PAPER_TOML, "configs/paper.toml")
            .unwrap_or_else(|e| unreachable!("the built-in paper config is valid: {e}"))
    }

    /// Checks that the model can be built with these values.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid =
            |field: &'static str, reason: String| Err(ConfigError::Invalid { field, reason });
        if self.name.is_empty() || self.name.len() > 16 || !self.name.is_ascii() {
            return invalid(
                "name",
                format!("{:?} must be 1 to 16 ASCII bytes", self.name),
            );
        }
        for (field, value) in [
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("ffn_dim", self.ffn_dim),
            ("decoder_layers", self.decoder_layers),
            ("polyline_hidden", self.polyline_hidden),
            ("n_agents_ctx", self.n_agents_ctx),
            ("history_stride", self.history_stride),
            ("n_polylines", self.n_polylines),
            ("d_e", self.d_e),
            ("primitive_hidden", self.primitive_hidden),
            ("k", self.k),
            ("scene_neighbours", self.scene_neighbours),
            ("relpose_hidden", self.relpose_hidden),
            ("scene_polylines", self.scene_polylines),
        ] {
            if value == 0 {
                return invalid(field, "must be at least 1".to_string());
            }
        }
        // Upper bounds: a config is a file, so a value that would allocate without end
        // (a width of a billion) is refused here, not found out by the allocator.
        for (field, value, most) in [
            ("d_model", self.d_model, 4096),
            ("heads", self.heads, 64),
            ("ffn_dim", self.ffn_dim, 16384),
            ("encoder_layers", self.encoder_layers, 64),
            ("decoder_layers", self.decoder_layers, 64),
            ("polyline_hidden", self.polyline_hidden, 4096),
            (
                "n_agents_ctx",
                self.n_agents_ctx,
                lamp_shared::limits::MAX_AGENTS,
            ),
            (
                "serving_agents_ctx",
                self.serving_agents_ctx,
                lamp_shared::limits::MAX_AGENTS,
            ),
            ("serving_polylines", self.serving_polylines, 1024),
            ("history_stride", self.history_stride, HISTORY_STEPS),
            ("n_polylines", self.n_polylines, 1024),
            ("n_points", self.n_points, 256),
            ("k", self.k, 4096),
            ("l", self.l, 4096),
            ("d_e", self.d_e, 4096),
            ("primitive_hidden", self.primitive_hidden, 4096),
            ("prior_points", self.prior_points, FUTURE_STEPS),
            ("scene_neighbours", self.scene_neighbours, 256),
            ("scene_agent_neighbours", self.scene_agent_neighbours, 256),
            ("relpose_hidden", self.relpose_hidden, 1024),
            ("scene_polylines", self.scene_polylines, 8192),
            ("target_context_layers", self.target_context_layers, 64),
            (
                "cover_routes",
                self.cover_routes,
                lamp_shared::limits::MODES - 1,
            ),
        ] {
            if value > most {
                return invalid(field, format!("{value} must be at most {most}"));
            }
        }
        if self.path_basis > 24 {
            return invalid(
                "path_basis",
                format!("{} must be at most 24 (0: no basis)", self.path_basis),
            );
        }
        let kinematic_form = match self.path_form {
            PathForm::Kinematic => Some("kinematic"),
            PathForm::KinematicResidual => Some("kinematic_residual"),
            PathForm::Frenet => Some("frenet"),
            PathForm::Residual => None,
        };
        if self.path_form == PathForm::Frenet && !self.align_intentions {
            return invalid(
                "path_form",
                "\"frenet\" needs align_intentions = true (reference lines)".to_string(),
            );
        }
        if let Some(form) = kinematic_form
            && self.path_basis == 0
        {
            return invalid(
                "path_basis",
                format!("path_form \"{form}\" needs a basis degree of at least 1"),
            );
        }
        if self.n_points < 2 {
            return invalid("n_points", format!("{} must be at least 2", self.n_points));
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return invalid(
                "heads",
                format!("{} does not divide d_model {}", self.heads, self.d_model),
            );
        }
        if self.l < MODES || self.l > self.k {
            return invalid(
                "l",
                format!("{} must lie in {MODES}..={} (modes..=k)", self.l, self.k),
            );
        }
        if self.serving_l != 0 && !(MODES..=self.l).contains(&self.serving_l) {
            return invalid(
                "serving_l",
                format!(
                    "{} must be 0 or lie in {MODES}..={} (modes..=l)",
                    self.serving_l, self.l
                ),
            );
        }
        if self.serving_decoder_layers > self.decoder_layers {
            return invalid(
                "serving_decoder_layers",
                format!(
                    "{} must be 0 or lie in 1..={} (decoder_layers)",
                    self.serving_decoder_layers, self.decoder_layers
                ),
            );
        }
        if !(1..=FUTURE_STEPS).contains(&self.prior_points) {
            return invalid(
                "prior_points",
                format!("{} must lie in 1..={FUTURE_STEPS}", self.prior_points),
            );
        }
        if self.intention == IntentionKind::Mtr && (self.l != self.k || self.serving_l != 0) {
            return invalid(
                "l",
                format!(
                    "MTR-style intentions decode all K = {} (l is {}, serving_l {})",
                    self.k, self.l, self.serving_l
                ),
            );
        }
        if self.quantizer == QuantizerKind::Fsq {
            let product: usize = self.fsq_levels.iter().product();
            if self.fsq_levels.is_empty() || self.fsq_levels.iter().any(|&n| n < 2) {
                return invalid(
                    "fsq_levels",
                    "needs at least one level count, each >= 2".into(),
                );
            }
            if product != self.k {
                return invalid(
                    "fsq_levels",
                    format!("product {product} must equal k {}", self.k),
                );
            }
        }
        for (field, value) in [
            ("polyline_spacing", self.polyline_spacing),
            ("map_radius", self.map_radius),
            ("agent_radius", self.agent_radius),
            ("alpha", self.alpha),
            ("nms_threshold", self.nms_threshold),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return invalid(field, format!("{value} must be finite and positive"));
            }
        }
        if !(0.0..0.9).contains(&self.dropout) {
            return invalid(
                "dropout",
                format!("{} must be at least 0 and below 0.9", self.dropout),
            );
        }
        for (field, value) in [
            ("lane_following_weight", self.lane_following_weight),
            ("off_route_weight", self.off_route_weight),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return invalid(field, format!("{value} must be between 0 and 1"));
            }
        }
        for (field, value) in [
            ("hold_speed", self.hold_speed),
            ("hold_radius", self.hold_radius),
            ("reach_margin", self.reach_margin),
            ("reach_brake", self.reach_brake),
            ("selection_spacing", self.selection_spacing),
            ("lambda_is", self.lambda_is),
            ("lambda_dmp", self.lambda_dmp),
            ("lambda_lane", self.lambda_lane),
            ("vq_beta", self.vq_beta),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return invalid(field, format!("{value} must be finite and non-negative"));
            }
        }
        Ok(())
    }

    /// History steps the model sees per agent: every `history_stride`-th, the last included.
    pub fn history_len(&self) -> usize {
        HISTORY_STEPS.div_ceil(self.history_stride.max(1))
    }

    /// Tokens per target: context agents plus map polylines.
    pub fn tokens(&self) -> usize {
        self.n_agents_ctx + self.n_polylines
    }

    /// Width of the primitive decoder's output: `2 * path_basis` Bernstein
    /// coefficients, or 60 x 2 coordinates without a basis.
    pub fn primitive_output_dim(&self) -> usize {
        if self.path_basis > 0 {
            2 * self.path_basis
        } else {
            2 * FUTURE_STEPS
        }
    }

    /// Width of the part of a decoder layer's head that gives a mode's path: as the
    /// primitives for [`PathForm::Residual`], speed and heading coefficients for
    /// [`PathForm::Kinematic`].
    pub fn head_path_dim(&self) -> usize {
        match self.path_form {
            PathForm::Residual => self.primitive_output_dim(),
            PathForm::Kinematic | PathForm::KinematicResidual | PathForm::Frenet => {
                crate::basis::kinematic_coefficients(self.path_basis)
            }
        }
    }

    /// Width of a decoder layer's head: the path part, then log sigma (60 x 2) and rho
    /// (60) of the GMM, then the mode score.
    pub fn head_output_dim(&self) -> usize {
        self.head_path_dim() + (GMM_PARAMS - 2) * FUTURE_STEPS + 1
    }

    /// Width of one intention query before its projection to `d_model`:
    /// the code e_k (D_e) concatenated with the embedded endpoint (d_model).
    pub fn query_input_dim(&self) -> usize {
        match self.intention {
            IntentionKind::Lamp => self.d_e + self.d_model,
            IntentionKind::Mtr => self.d_model,
        }
    }

    /// Multiply-add FLOPs (2 per multiply-add) of one served forward pass for one target
    /// (what `lampd bench infer` divides by the time), counted from the layer shapes:
    /// matmuls and attention products, not elementwise ops. Serving computes no dense
    /// future and only the path and score columns of each decoder head
    /// (`LampModel::serving`), so neither is counted.
    pub fn flops_per_target(&self) -> u64 {
        let d = self.d_model as u64;
        let h = self.polyline_hidden as u64;
        let ffn = self.ffn_dim as u64;
        let a = self.n_agents_ctx as u64;
        let p = self.n_polylines as u64;
        let n = self.tokens() as u64;
        let l = self.l as u64;
        let k = self.k as u64;
        let t = self.history_len() as u64;
        let f = FUTURE_STEPS as u64;
        let mm = |m: u64, kk: u64, nn: u64| 2 * m * kk * nn;
        // PointNet polyline encoders: in -> h -> h per point, max-pool, h -> d per polyline.
        let agents = mm(a * t, AGENT_STEP_FEATURES as u64, h) + mm(a * t, h, h) + mm(a, h, d);
        let map_points = p * self.n_points as u64;
        let map = mm(map_points, MAP_POINT_FEATURES as u64, h) + mm(map_points, h, h) + mm(p, h, d);
        let pos = mm(n, 2, d);
        // Encoder layer: qkv + out projections, scores and weighted sum, feed-forward.
        let enc_layer =
            mm(n, d, 3 * d) + mm(n, d, d) + 2 * mm(n, d, n) + mm(n, d, ffn) + mm(n, ffn, d);
        let encoder = self.encoder_layers as u64 * enc_layer;
        // Paths from basis coefficients: 2 x degree by degree x 60 per mode.
        let basis = mm(2 * l, self.path_basis as u64, f);
        // Selector: the context against K projected queries.
        let selector = match self.intention {
            IntentionKind::Lamp => mm(1, d, k),
            IntentionKind::Mtr => 0,
        };
        // Decoder layer: self-attention among L, cross-attention to N tokens, FFN, the
        // query-position embedding of the path endpoint (its sine features through an
        // MLP), and the head's path and score columns.
        let dec_layer = mm(l, d, 3 * d)
            + mm(l, d, d)
            + 2 * mm(l, d, l)
            + mm(l, d, d)
            + mm(n, d, 2 * d)
            + mm(l, d, d)
            + 2 * mm(l, d, n)
            + mm(l, d, ffn)
            + mm(l, ffn, d)
            + mm(l, 4 * ENDPOINT_BANDS as u64, d)
            + mm(l, d, d)
            + mm(l, d, self.head_path_dim() as u64 + 1)
            + basis;
        let decoder = self.decoder_layers as u64 * dec_layer;
        match self.backbone {
            Backbone::Target => agents + map + pos + encoder + selector + decoder,
            // The encoders run once per scene ([`ModelConfig::flops_per_scene`]); each
            // target embeds the pose of its context tokens and decodes.
            Backbone::Scene => {
                let dr = self.relpose_hidden as u64;
                let context = mm(n, RELPOSE_FEATURES as u64, dr) + mm(n, dr, dr) + mm(n, dr, d);
                // The target's token over its context: keys and values of every context
                // token; query, scores, weighted sum, output and feed-forward of one.
                let target_layer = mm(n, d, 2 * d)
                    + mm(1, d, d)
                    + 2 * mm(1, d, n)
                    + mm(1, d, d)
                    + mm(1, d, ffn)
                    + mm(1, ffn, d);
                let target_context = self.target_context_layers as u64 * target_layer;
                context + target_context + selector + decoder
            }
        }
    }

    /// Multiply-add FLOPs (2 per multiply-add) of one forward pass over a scene of
    /// `agents` agent tokens and `polylines` map tokens with `targets` targets.
    pub fn flops_per_scene(&self, agents: usize, polylines: usize, targets: usize) -> u64 {
        let per_target = self.flops_per_target() * targets as u64;
        if self.backbone == Backbone::Target {
            return per_target;
        }
        let mm = |m: u64, kk: u64, nn: u64| 2 * m * kk * nn;
        let (d, h, ffn) = (
            self.d_model as u64,
            self.polyline_hidden as u64,
            self.ffn_dim as u64,
        );
        let (a, p, t) = (agents as u64, polylines as u64, self.history_len() as u64);
        let n = a + p;
        let kn = self.scene_neighbours as u64;
        let dr = self.relpose_hidden as u64;
        let agent_enc = mm(a * t, AGENT_STEP_FEATURES as u64, h) + mm(a * t, h, h) + mm(a, h, d);
        let points = p * self.n_points as u64;
        let map_enc = mm(points, MAP_POINT_FEATURES as u64, h) + mm(points, h, h) + mm(p, h, d);
        let relpose = mm(n * kn, RELPOSE_FEATURES as u64, dr) + mm(n * kn, dr, dr);
        // Scene encoder layer: q, kv and out projections of every token, the pose of each
        // neighbour into keys and values, scores and weighted sum, feed-forward.
        let layer = mm(n, d, 3 * d)
            + mm(n, d, d)
            + mm(n * kn, dr, 2 * d)
            + 2 * mm(n, d, kn)
            + mm(n, d, ffn)
            + mm(n, ffn, d);
        agent_enc + map_enc + relpose + self.encoder_layers as u64 * layer + per_target
    }
}

/// The text of `configs/lamp-s.toml`, built in.
pub const LAMP_S_TOML: &str = include_str!("../../configs/lamp-s.toml");
/// The text of `configs/mtr-s.toml`, built in.
pub const MTR_S_TOML: &str = include_str!("../../configs/mtr-s.toml");
/// The text of `configs/lamp-scene.toml`, built in.
pub const LAMP_SCENE_TOML: &str = include_str!("../../configs/lamp-scene.toml");
/// The text of `configs/mtr-scene.toml`, built in.
pub const MTR_SCENE_TOML: &str = include_str!("../../configs/mtr-scene.toml");
/// The text of `configs/paper.toml`, built in.
pub const PAPER_TOML: &str = include_str!("../../configs/paper.toml");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn built_in_configs_parse_and_validate() {
        let s = ModelConfig::lamp_s();
        assert_eq!(s.intention, IntentionKind::Lamp);
        let m = ModelConfig::mtr_s();
        assert_eq!(m.intention, IntentionKind::Mtr);
        assert_eq!(m.l, m.k);
        let p = ModelConfig::paper();
        assert_eq!((p.d_e, p.k, p.l, p.d_model), (512, 64, 16, 256));
        assert_eq!((p.encoder_layers, p.decoder_layers), (6, 6));
    }

    #[test]
    fn serving_decodes_serving_l_intentions_where_set() {
        let lamp = ModelConfig {
            serving_l: 12,
            ..ModelConfig::lamp_scene()
        };
        assert!(lamp.serving_l < lamp.l);
        let serving = lamp.for_serving();
        assert_eq!((serving.l, serving.serving_l), (lamp.serving_l, 0));
        assert!(serving.validate().is_ok());
        // serving_agents_ctx and serving_polylines: the context a target decodes against.
        let wider = ModelConfig {
            serving_agents_ctx: 10,
            serving_polylines: 24,
            ..ModelConfig::lamp_s()
        };
        let serving = wider.for_serving();
        assert_eq!((serving.n_agents_ctx, serving.n_polylines), (10, 24));
        assert_eq!(
            (serving.serving_agents_ctx, serving.serving_polylines),
            (0, 0)
        );
        assert!(serving.validate().is_ok());
        let refused = ModelConfig {
            serving_polylines: 5000,
            ..ModelConfig::lamp_s()
        };
        assert!(matches!(
            refused.validate(),
            Err(ConfigError::Invalid {
                field: "serving_polylines",
                ..
            })
        ));
        // serving_decoder_layers: the layers serving runs, the first of them.
        let first = ModelConfig {
            serving_decoder_layers: 1,
            ..ModelConfig::lamp_scene()
        }
        .for_serving();
        assert_eq!((first.decoder_layers, first.serving_decoder_layers), (1, 0));
        assert!(first.validate().is_ok());
        // Without serving_l (lamp-s, MTR, the paper), serving decodes what training does.
        for config in [
            ModelConfig::lamp_s(),
            ModelConfig::mtr_s(),
            ModelConfig::paper(),
        ] {
            assert_eq!(config.for_serving(), config);
        }
    }

    #[test]
    fn every_ablation_config_parses_and_names_itself_after_its_file() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/ablations");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().and_then(|e| e.to_str()) != Some("toml") {
                continue;
            }
            let config = ModelConfig::from_file(&path).unwrap();
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap();
            assert_eq!(config.name, stem, "{}", path.display());
            seen += 1;
        }
        assert!(seen >= 10, "{seen} ablation configs in {}", dir.display());
        let intention = ModelConfig::from_file(&dir.join("lamp-s-intention.toml")).unwrap();
        assert_eq!(intention.positive_mode, PositiveMode::Intention);
        assert_eq!(ModelConfig::lamp_s().positive_mode, PositiveMode::Predicted);
    }

    #[test]
    fn sizes_past_their_bound_are_refused_with_the_field() {
        for (field, text) in [
            ("d_model", "d_model = 1000000000"),
            ("n_points", "n_points = 100000"),
            ("scene_neighbours", "scene_neighbours = 1000000"),
            ("scene_agent_neighbours", "scene_agent_neighbours = 1000000"),
        ] {
            let key = text.split(' ').next().unwrap_or_default();
            let body: String = LAMP_SCENE_TOML
                .lines()
                .filter(|l| !l.starts_with(&format!("{key} =")))
                .chain(std::iter::once(text))
                .collect::<Vec<_>>()
                .join("\n");
            match ModelConfig::from_toml_str(&body, "test.toml") {
                Err(ConfigError::Invalid { field: f, reason }) => {
                    assert_eq!(f, field);
                    assert!(reason.contains("at most"), "{reason}");
                }
                other => panic!("{field}: {other:?}"),
            }
        }
    }

    #[test]
    fn invalid_values_are_refused_with_the_field() {
        let refused =
            |c: ModelConfig, field: &str| c.validate().unwrap_err().to_string().contains(field);
        let mut c = ModelConfig::lamp_s();
        c.heads = 3;
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("heads"), "{err}");
        let mut c = ModelConfig::lamp_s();
        c.l = 2;
        assert!(c.validate().unwrap_err().to_string().contains("`l`"));
        for dropout in [-0.1, 0.9, f32::NAN] {
            let mut c = ModelConfig::lamp_s();
            c.dropout = dropout;
            assert!(refused(c, "dropout"), "dropout {dropout}");
        }
        // Serving decodes at most the intentions it was trained with, and MTR all K.
        let mut c = ModelConfig::lamp_s();
        c.serving_l = c.l + 1;
        assert!(refused(c, "serving_l"));
        let mut c = ModelConfig::lamp_s();
        c.serving_l = 2;
        assert!(refused(c, "serving_l"));
        // Serving runs at most the decoder layers there are.
        let mut c = ModelConfig::lamp_s();
        c.serving_decoder_layers = c.decoder_layers + 1;
        assert!(refused(c, "serving_decoder_layers"));
        let mut c = ModelConfig::mtr_s();
        c.serving_l = 16;
        assert!(refused(c, "`l`"));
        let mut c = ModelConfig::lamp_s();
        c.prior_points = 0;
        assert!(refused(c, "prior_points"));
        let mut c = ModelConfig::lamp_s();
        c.lambda_lane = -1.0;
        assert!(refused(c, "lambda_lane"));
        // Frenet modes need the reference lines of aligned intentions.
        let mut c = ModelConfig::lamp_s();
        assert_eq!((c.path_form, c.align_intentions), (PathForm::Frenet, true));
        c.align_intentions = false;
        assert!(refused(c, "path_form"));
        let mut c = ModelConfig::lamp_s();
        c.reach_margin = -1.0;
        assert!(refused(c, "reach_margin"));
        for w in [-0.1, 1.5, f32::NAN] {
            let mut c = ModelConfig::lamp_s();
            c.lane_following_weight = w;
            assert!(refused(c, "lane_following_weight"));
            let mut c = ModelConfig::lamp_s();
            c.off_route_weight = w;
            assert!(refused(c, "off_route_weight"));
        }
        for bad in [-1.0, f32::NAN, f32::INFINITY] {
            let mut c = ModelConfig::lamp_s();
            c.hold_speed = bad;
            assert!(refused(c, "hold_speed"));
            let mut c = ModelConfig::lamp_s();
            c.hold_radius = bad;
            assert!(refused(c, "hold_radius"));
        }
        let mut c = ModelConfig::lamp_s();
        c.quantizer = QuantizerKind::Fsq;
        c.fsq_levels = vec![4, 4];
        assert!(c.validate().unwrap_err().to_string().contains("fsq_levels"));
        let err = ModelConfig::from_toml_str("name = 3", "<test>").unwrap_err();
        assert!(err.to_string().contains("<test>"));
    }

    /// Every key of the shipped configs set to values at and past its bounds (zero, one,
    /// huge, negative, NaN, another type): each is parsed or refused, never a panic, and
    /// what is accepted serves with a config that validates too, and can be built.
    #[test]
    fn any_value_of_any_key_is_taken_or_refused_and_what_is_taken_serves() {
        let values = [
            "0",
            "1",
            "2",
            "6",
            "7",
            "64",
            "4096",
            "1000000000",
            "-1",
            "0.5",
            "-0.5",
            "1e30",
            "nan",
            "inf",
            "true",
            "\"frenet\"",
            "\"x\"",
            "[]",
        ];
        let (mut taken, mut refused) = (0, 0);
        for text in [LAMP_S_TOML, LAMP_SCENE_TOML, MTR_S_TOML] {
            let keys: Vec<&str> = text
                .lines()
                .filter(|l| !l.starts_with('#') && !l.starts_with("name") && l.contains(" = "))
                .filter_map(|l| l.split(" = ").next())
                .collect();
            for key in keys {
                for value in values {
                    let mutated: String = text
                        .lines()
                        .map(|l| {
                            if l.starts_with(&format!("{key} = ")) {
                                format!("{key} = {value}\n")
                            } else {
                                format!("{l}\n")
                            }
                        })
                        .collect();
                    match ModelConfig::from_toml_str(&mutated, "<mutated>") {
                        Ok(config) => {
                            taken += 1;
                            let serving = config.for_serving();
                            assert!(
                                serving.validate().is_ok(),
                                "{key} = {value}: serves with an invalid config"
                            );
                            // Modest sizes only are built (a width of 4096 is valid, and slow).
                            if [config.d_model, config.ffn_dim, config.k, config.l]
                                .iter()
                                .all(|&n| n <= 256)
                                && config.encoder_layers <= 8
                                && config.decoder_layers <= 8
                            {
                                let _ = crate::model::LampModel::new(
                                    &serving,
                                    &burn::prelude::Device::flex(),
                                );
                            }
                        }
                        // A value no bound takes names its field.
                        Err(ConfigError::Invalid { .. }) => refused += 1,
                        // A value of another type names the file.
                        Err(e) => {
                            assert!(e.to_string().contains("<mutated>"), "{key} = {value}: {e}");
                            refused += 1;
                        }
                    }
                }
            }
        }
        assert!(
            taken > 100 && refused > 100,
            "{taken} taken, {refused} refused"
        );
    }

    #[test]
    fn flops_grow_with_layers() {
        let mut c = ModelConfig::lamp_s();
        let base = c.flops_per_target();
        c.encoder_layers += 1;
        assert!(c.flops_per_target() > base);
        assert!(ModelConfig::paper().flops_per_target() > base);
    }
}

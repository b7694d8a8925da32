//! The one model interface: what a model reads and what it returns.
//!
//! Inputs are named as the model's [`TaskSpec`] names them; the engine builds
//! them from the spec. Inputs of variable length (clips and series capped
//! at a length) come padded at the end to the longest sample of the batch,
//! with a `[B, L]` mask: 1 at real positions, 0 at padding.

use std::collections::BTreeMap;

use burn::tensor::Tensor;
use vitac_data::task::{InputKind, TaskSpec};

/// A batched input tensor of any rank.
#[derive(Debug, Clone)]
pub enum Values {
    /// Scalars `[B, P]`.
    R2(Tensor<2>),
    /// Series `[B, L, C]`.
    R3(Tensor<3>),
    /// Images `[B, C, H, W]`.
    R4(Tensor<4>),
    /// Clips and moments `[B, L, 3, H, W]`.
    R5(Tensor<5>),
}

impl Values {
    pub fn dims(&self) -> Vec<usize> {
        match self {
            Values::R2(t) => t.dims().to_vec(),
            Values::R3(t) => t.dims().to_vec(),
            Values::R4(t) => t.dims().to_vec(),
            Values::R5(t) => t.dims().to_vec(),
        }
    }
}

/// One named input: values and, for variable-length inputs, the `[B, L]` mask.
#[derive(Debug, Clone)]
pub struct Input {
    pub values: Values,
    pub mask: Option<Tensor<2>>,
}

/// Batched inputs by name.
#[derive(Debug, Clone, Default)]
pub struct Inputs {
    map: BTreeMap<String, Input>,
    /// Sample keys by input name (see [`Inputs::keys`]).
    keys: BTreeMap<String, Vec<Option<u64>>>,
}

macro_rules! getter {
    ($fn:ident, $variant:ident, $rank:literal, $what:literal) => {
        #[doc = concat!("Input `name` as a rank-", stringify!($rank), " tensor (", $what, ").")]
        pub fn $fn(&self, name: &str) -> Result<Tensor<$rank>, InputError> {
            match self.map.get(name).map(|i| &i.values) {
                Some(Values::$variant(t)) => Ok(t.clone()),
                Some(other) => Err(InputError::Shape {
                    input: name.to_string(),
                    expected: $what.to_string(),
                    found: format!("{:?}", other.dims()),
                }),
                None => Err(InputError::Missing(name.to_string())),
            }
        }
    };
}

impl Inputs {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn insert(&mut self, name: &str, values: Values, mask: Option<Tensor<2>>) {
        self.map.insert(name.to_string(), Input { values, mask });
    }
    /// Builder form of [`Inputs::insert`].
    pub fn with(mut self, name: &str, values: Values, mask: Option<Tensor<2>>) -> Self {
        self.insert(name, values, mask);
        self
    }
    pub fn get(&self, name: &str) -> Option<&Input> {
        self.map.get(name)
    }
    /// Sets the sample keys of input `name` (see [`Inputs::keys`]).
    pub fn set_keys(&mut self, name: &str, keys: Vec<Option<u64>>) {
        self.keys.insert(name.to_string(), keys);
    }
    /// The identity of each step's sample of a clip input, `[B * L]`
    /// row-major, `None` at padding. The engine sets keys only where the
    /// values are a recording's own frames (no augmentation drawn), so equal
    /// keys mean equal values, and a model may cache what its frozen
    /// per-frame parts compute from them.
    pub fn keys(&self, name: &str) -> Option<&[Option<u64>]> {
        self.keys.get(name).map(|k| k.as_slice())
    }
    pub fn contains(&self, name: &str) -> bool {
        self.map.contains_key(name)
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.map.keys().map(|s| s.as_str())
    }
    /// The `[B, L]` mask of a variable-length input (None: every position is real).
    pub fn mask(&self, name: &str) -> Option<Tensor<2>> {
        self.map.get(name).and_then(|i| i.mask.clone())
    }
    /// The batch size (0 with no inputs).
    pub fn batch(&self) -> usize {
        self.map
            .values()
            .next()
            .map(|i| i.values.dims()[0])
            .unwrap_or(0)
    }
    getter!(scalars, R2, 2, "[B, P]");
    getter!(series, R3, 3, "[B, L, C]");
    getter!(image, R4, 4, "[B, C, H, W]");
    getter!(clip, R5, 5, "[B, L, 3, H, W]");
}

/// One expected dimension of an input (after the batch dimension).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    Is(usize),
    AtMost(usize),
    /// Set by the data (e.g. the number of taxel channels).
    Any,
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Is(n) => write!(f, "{n}"),
            Dim::AtMost(n) => write!(f, "<={n}"),
            Dim::Any => write!(f, "*"),
        }
    }
}

/// The per-sample shape an input of `kind` has, as the spec declares it.
pub fn expected_shape(kind: &InputKind) -> Vec<Dim> {
    use vitac_data::task::Length;
    let len = |l: &Length| match *l {
        Length::Fixed(n) => Dim::Is(n),
        Length::UpTo(n) => Dim::AtMost(n),
    };
    let stacked = |n: Option<usize>, size: (usize, usize)| match n {
        Some(n) => Dim::Is(n * size.1),
        None => Dim::Any,
    };
    match kind {
        InputKind::Clip {
            streams,
            length,
            size,
            ..
        } => vec![
            len(length),
            Dim::Is(3),
            stacked(streams.count(), *size),
            Dim::Is(size.0),
        ],
        InputKind::Moments {
            streams,
            moments,
            size,
        } => vec![
            Dim::Is(moments.len()),
            Dim::Is(3),
            stacked(streams.count(), *size),
            Dim::Is(size.0),
        ],
        InputKind::Series { length, .. } | InputKind::Stacked { length, .. } => {
            vec![len(length), Dim::Any]
        }
        InputKind::SeriesImage { rows, .. } => vec![Dim::Is(1), Dim::Is(*rows), Dim::Any],
        InputKind::Scalars { fields, .. } => vec![Dim::Is(fields.len())],
    }
}

/// Checks that `x` holds every input of `spec` with the declared shape.
pub fn check_against(spec: &TaskSpec, x: &Inputs) -> Result<(), InputError> {
    for input in &spec.inputs {
        let got = x
            .get(&input.name)
            .ok_or_else(|| InputError::Missing(input.name.clone()))?
            .values
            .dims();
        let want = expected_shape(&input.kind);
        let fits = got.len() == want.len() + 1
            && want.iter().zip(&got[1..]).all(|(w, &g)| match *w {
                Dim::Is(n) => g == n,
                Dim::AtMost(n) => g <= n && g > 0,
                Dim::Any => g > 0,
            });
        if !fits {
            let w: Vec<String> = want.iter().map(|d| d.to_string()).collect();
            return Err(InputError::Shape {
                input: input.name.clone(),
                expected: format!("[B, {}]", w.join(", ")),
                found: format!("{got:?}"),
            });
        }
    }
    Ok(())
}

/// One attention map a model exposes for explanations.
#[derive(Debug, Clone)]
pub struct AttentionMap {
    pub name: String,
    /// `[N, heads, Lq, Lk]`.
    pub weights: Tensor<4>,
    /// Where the query and key tokens lie in the inputs (None: not placed,
    /// so the map can be listed but not painted).
    pub queries: Option<TokenPlace>,
    pub keys: Option<TokenPlace>,
    /// Where the attended values go, for attention rollout (None: the model
    /// does not say, and no rollout passes through this map).
    pub flow: Option<Flow>,
}

impl AttentionMap {
    /// A map with no placement.
    pub fn new(name: impl Into<String>, weights: Tensor<4>) -> Self {
        AttentionMap {
            name: name.into(),
            weights,
            queries: None,
            keys: None,
            flow: None,
        }
    }
    /// The map with its query and key tokens placed.
    pub fn placed(mut self, queries: TokenPlace, keys: TokenPlace) -> Self {
        self.queries = Some(queries);
        self.keys = Some(keys);
        self
    }
    /// The map with its values' destination (see [`Flow`]).
    pub fn flowing(mut self, step: usize, into: &[&str]) -> Self {
        self.flow = Some(Flow {
            step,
            into: into.iter().map(|s| s.to_string()).collect(),
            mixing: Mixing::Attention,
        });
        self
    }
    /// The map as exact mixing weights of one step into `into` (see [`Mixing::Exact`]).
    pub fn mixing_exactly(mut self, step: usize, into: &[&str]) -> Self {
        self = self.flowing(step, into);
        if let Some(flow) = &mut self.flow {
            flow.mixing = Mixing::Exact;
        }
        self
    }
}

/// Feature maps `[N, C, h, w]` placed on an input (the `N` axis and the
/// `h x w` grid as a [`TokenPlace`] says): a CNN's last convolutional maps
/// for Grad-CAM (Selvaraju et al. 2017), or features a model's paper shows
/// as they are (VTFSA's Fig. 8). From `forward_cam` on a frozen model on an
/// autodiff device the maps are a tracked leaf: the gradient of a logit
/// with respect to them is read from them after its backward pass.
#[derive(Debug, Clone)]
pub struct PlacedMaps {
    pub name: String,
    pub maps: Tensor<4>,
    pub place: TokenPlace,
}

/// Where one side's tokens of an attention map lie in the model's inputs:
/// how the map's first axis `N` and its token axis index the input's frames
/// (or series steps) and a grid of cells over each frame. Grids are drawn
/// stretched over the whole frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenPlace {
    /// `N = batch x frames`: map `n` is frame `n % frames` of sample
    /// `n / frames`; its tokens `lead` tokens of no place (a frame's CLS),
    /// then a `rows x cols` grid, row-major.
    PerFrame {
        input: String,
        frames: usize,
        rows: usize,
        cols: usize,
        lead: usize,
    },
    /// `N = batch x (lead + rows x cols)`: map `n` is position
    /// `n % (lead + rows cols)` of sample `n / (lead + rows cols)`, the
    /// `lead` positions first, then the cells row-major; its tokens are that
    /// position in each of `frames` frames (attention over time).
    PerCell {
        input: String,
        frames: usize,
        rows: usize,
        cols: usize,
        lead: usize,
    },
    /// `N = batch`; tokens a `rows x cols` grid over frame `frame` of the input.
    Frame {
        input: String,
        frame: usize,
        rows: usize,
        cols: usize,
    },
    /// `N = batch`; token `s` reads steps `s .. s + span` of the input (its
    /// frames or a series' samples): a Conv1D of kernel `span`, stride 1, no
    /// padding (`span` 1: a step-wise projection).
    Steps { input: String, span: usize },
    /// VTFSA's slice concatenation: `N = batch`; tokens a
    /// `(vision.0 tactile.0) x (vision.1 tactile.1)` grid whose cell (i, j)
    /// pairs visual cell (i / tactile.0, j / tactile.1) with tactile cell
    /// (i % tactile.0, j % tactile.1), both of frame `frame` of their input.
    SlicePairs {
        frame: usize,
        vision: (usize, usize),
        tactile: (usize, usize),
    },
}

impl TokenPlace {
    /// The `(rows, cols)` grid of a grid placement (None for steps and pairs).
    pub fn grid(&self) -> Option<(usize, usize)> {
        match *self {
            TokenPlace::PerFrame { rows, cols, .. }
            | TokenPlace::PerCell { rows, cols, .. }
            | TokenPlace::Frame { rows, cols, .. } => Some((rows, cols)),
            _ => None,
        }
    }
}

/// One place the head reads a stream from, for attention rollout: the
/// stream's tokens after rollout step `after_step` (the maps of later steps
/// do not reach it), laid out as `tokens` says, averaged by the head. Each
/// readout gets an equal share of the output's relevance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Readout {
    pub after_step: usize,
    pub tokens: TokenPlace,
}

/// Where a map's attended values go, for attention rollout: maps of one
/// `step` read the streams as they were before the step, and each adds its
/// context (at the query tokens' positions) to every stream named in `into`
/// with a residual. A self-attention layer is one map into its own stream;
/// STR-CMFNet's cross-modal fusion is two maps of one step, each into both
/// streams (both contexts are concatenated into each stream's projection).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Flow {
    pub step: usize,
    pub into: Vec<String>,
    pub mixing: Mixing,
}

/// How a rollout step weighs a map against the residual.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mixing {
    /// Attention: the residual keeps half, the maps of the step share the
    /// other half (Abnar and Zuidema's 0.5 A + 0.5 I).
    Attention,
    /// The map's rows are the shares each query token takes from the keys,
    /// the rest of the row staying on the residual (a gated sum whose gates
    /// the model knows, e.g. STR-CMFNet's FRM).
    Exact,
}

/// Model outputs: logits per head (`[B, classes_h]`, in the order of the
/// task's heads), optional auxiliary losses to add to the training loss, and
/// optional attention maps.
#[derive(Debug, Clone)]
pub struct Outputs {
    pub logits: Vec<Tensor<2>>,
    /// Scalar losses `[1]` the model adds (e.g. a quality judger's), weighted as returned.
    pub aux_losses: Vec<Tensor<1>>,
    pub attention: Vec<AttentionMap>,
    /// True when `attention` holds every map that mixes tokens (each with a
    /// [`Flow`]), so a rollout over them accounts for the whole network
    /// (patch merges and token-wise layers aside).
    pub attention_complete: bool,
    /// Where the head reads the streams, for rollout (empty: the last
    /// tokens of each stream, averaged).
    pub readouts: Vec<Readout>,
    /// Feature maps for Grad-CAM (only from `forward_cam`).
    pub cam: Vec<PlacedMaps>,
    /// Feature maps to show as they are, strongest channel first picked by
    /// the caller (only from `forward_explained`; VTFSA's Fig. 8).
    pub features: Vec<PlacedMaps>,
}

impl Outputs {
    pub fn logits(logits: Vec<Tensor<2>>) -> Self {
        Outputs {
            logits,
            aux_losses: vec![],
            attention: vec![],
            attention_complete: false,
            readouts: vec![],
            cam: vec![],
            features: vec![],
        }
    }
}

/// Inputs that do not fit a model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("the model needs an input named {0:?}")]
    Missing(String),
    #[error("{input} input: expected {expected}, found {found}")]
    Shape {
        input: String,
        expected: String,
        found: String,
    },
}

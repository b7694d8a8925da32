//! Relevance placed back on a model's inputs: each attention map's
//! received attention, and the rollout over the maps of a model that
//! exposes every token mixing (`Outputs::attention_complete`).
//!
//! Rules (each a choice, written down):
//! - heads are averaged (Abnar and Zuidema 2020, as [`super::rollout`]);
//! - one map's picture is the attention each key token receives, averaged
//!   over the queries of its group (a frame, a cell, or the whole sequence);
//! - rollout walks the maps' steps from the last to the first, carrying a
//!   relevance row vector per stream: at the end, uniform over each stream's
//!   tokens (the heads pool by means: without a CLS token, relevance is the
//!   mean of the output rows; with a CLS token a frame, on the CLS tokens
//!   the head reads), the streams sharing it equally. A step whose
//!   maps add their contexts to a stream keeps half of its relevance on the
//!   residual and gives the other half to the keys of those maps, in equal
//!   shares per map: 0.5 I + 0.5 A for one self-attention map. Two maps of
//!   one step into both streams (STR-CMFNet's fusion: both contexts are
//!   concatenated into each stream's projection) give each stream
//!   0.5 I + 0.25 A_(v<-t) + 0.25 A_(t<-v) over the joint tokens. These are
//!   Chefer et al.'s (2021) bi-modal update rules in their rollout form:
//!   four relevance blocks (vision->vision, vision->tactile, ...) grow by the
//!   attention of each layer, with heads weighted by their mean rather than
//!   by gradient x attention (no gradient of an intermediate tensor is taken).
//! - a patch merge (a stream's grid shrinking between steps, as
//!   ceil(n / 2)) passes each coarse token's relevance to the fine tokens
//!   under it in equal shares: the merge is a learned linear map of its 2x2
//!   children, and equal shares are the rollout's assumption for it;
//! - a gated sum whose gates the model knows (STR-CMFNet's FRM adds g times
//!   the other stream's feature at the same grid position) is a map of
//!   exact shares ([`Mixing::Exact`]): g / (1 + g) to the other stream's
//!   token, the rest to the stream's own;
//! - token-wise layers (MLPs, norms) are the identity.

use std::collections::BTreeMap;

use vitac_models::burn::tensor::Tensor;
use vitac_models::{AttentionMap, Flow, Mixing, TokenPlace};

/// Why relevance could not be placed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HeatError {
    #[error("attention map {map}: {message}")]
    Map { map: String, message: String },
    #[error("rollout: {0}")]
    Rollout(String),
}

fn map_error(map: &str, message: impl Into<String>) -> HeatError {
    HeatError::Map {
        map: map.into(),
        message: message.into(),
    }
}

/// One attention map of one sample on the host, heads averaged.
#[derive(Debug, Clone, PartialEq)]
pub struct HostMap {
    pub name: String,
    pub heads: usize,
    /// Maps of the sample (frames, cells, or 1): the weights' first axis.
    pub groups: usize,
    pub lq: usize,
    pub lk: usize,
    /// `[groups, lq, lk]`, row-major, rows summing to 1.
    pub mean: Vec<f64>,
    pub queries: Option<TokenPlace>,
    pub keys: Option<TokenPlace>,
    pub flow: Option<Flow>,
}

/// The groups a placement gives each sample (None: not known from it).
fn groups_of(place: &TokenPlace) -> usize {
    match place {
        TokenPlace::PerFrame { frames, .. } => *frames,
        TokenPlace::PerCell {
            rows, cols, lead, ..
        } => lead + rows * cols,
        _ => 1,
    }
}

/// The tokens of one group a placement places (None: any number, steps).
fn tokens_of(place: &TokenPlace) -> Option<usize> {
    match place {
        TokenPlace::PerFrame {
            rows, cols, lead, ..
        } => Some(lead + rows * cols),
        TokenPlace::PerCell { frames, .. } => Some(*frames),
        TokenPlace::Frame { rows, cols, .. } => Some(rows * cols),
        TokenPlace::SlicePairs {
            vision, tactile, ..
        } => Some(vision.0 * vision.1 * tactile.0 * tactile.1),
        TokenPlace::Steps { .. } => None,
    }
}

impl HostMap {
    /// The first sample's maps of `map`, from a forward pass at batch 1.
    pub fn from_map(map: &AttentionMap) -> Result<Self, HeatError> {
        let [n, heads, lq, lk] = map.weights.dims();
        let values = read(map.weights.clone()).map_err(|e| map_error(&map.name, e))?;
        Self::from_values(
            HostMap {
                name: map.name.clone(),
                heads,
                groups: n,
                lq,
                lk,
                mean: vec![],
                queries: map.queries.clone(),
                keys: map.keys.clone(),
                flow: map.flow.clone(),
            },
            &values,
        )
    }

    /// `values` `[groups, heads, lq, lk]` (the dims in `shell`) averaged over heads.
    pub fn from_values(shell: HostMap, values: &[f32]) -> Result<Self, HeatError> {
        let HostMap {
            groups,
            heads,
            lq,
            lk,
            ..
        } = shell;
        if values.len() != groups * heads * lq * lk || heads == 0 {
            return Err(map_error(&shell.name, "weights do not match their dims"));
        }
        for (place, len) in [(&shell.queries, lq), (&shell.keys, lk)] {
            let Some(place) = place else { continue };
            if groups_of(place) != groups {
                return Err(map_error(
                    &shell.name,
                    format!(
                        "{groups} maps for one sample, but its placement {place:?} gives {}",
                        groups_of(place)
                    ),
                ));
            }
            if tokens_of(place).is_some_and(|n| n != len) {
                return Err(map_error(
                    &shell.name,
                    format!(
                        "{len} tokens, but its placement {place:?} places {:?}",
                        tokens_of(place)
                    ),
                ));
            }
        }
        let mut mean = vec![0.0; groups * lq * lk];
        for g in 0..groups {
            for h in 0..heads {
                let src = &values[(g * heads + h) * lq * lk..][..lq * lk];
                let dst = &mut mean[g * lq * lk..][..lq * lk];
                for (d, &s) in dst.iter_mut().zip(src) {
                    *d += s as f64 / heads as f64;
                }
            }
        }
        Ok(HostMap { mean, ..shell })
    }

    /// Queries and keys in different inputs (slice pairs hold both).
    pub fn is_cross_modal(&self) -> bool {
        let input = |p: &Option<TokenPlace>| match p {
            Some(TokenPlace::PerFrame { input, .. })
            | Some(TokenPlace::PerCell { input, .. })
            | Some(TokenPlace::Frame { input, .. })
            | Some(TokenPlace::Steps { input, .. }) => Some(input.clone()),
            _ => None,
        };
        matches!(self.keys, Some(TokenPlace::SlicePairs { .. }))
            || input(&self.queries) != input(&self.keys)
    }

    fn at(&self, g: usize, i: usize, j: usize) -> f64 {
        self.mean[(g * self.lq + i) * self.lk + j]
    }
}

fn read(t: Tensor<4>) -> Result<Vec<f32>, String> {
    t.try_into_vec_as::<f32>()
        .map_err(|e| format!("reading weights: {e:?}"))
}

/// Relevance over one input: a `rows x cols` grid (row-major) for each
/// frame (or series step) that has any; steps have a 1 x 1 grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Heat {
    pub input: String,
    pub rows: usize,
    pub cols: usize,
    pub frames: BTreeMap<usize, Vec<f64>>,
}

impl Heat {
    fn new(input: &str, rows: usize, cols: usize) -> Self {
        Heat {
            input: input.into(),
            rows,
            cols,
            frames: BTreeMap::new(),
        }
    }
    fn add(&mut self, frame: usize, cell: usize, v: f64) {
        let n = self.rows * self.cols;
        self.frames.entry(frame).or_insert_with(|| vec![0.0; n])[cell] += v;
    }
    /// The sum over every frame and cell.
    pub fn total(&self) -> f64 {
        self.frames.values().flatten().sum()
    }
    /// The largest value of any cell.
    pub fn max(&self) -> f64 {
        self.frames.values().flatten().cloned().fold(0.0, f64::max)
    }
    /// (frame, row, col) of the largest cell.
    pub fn peak(&self) -> Option<(usize, usize, usize)> {
        let mut best: Option<(f64, usize, usize)> = None;
        for (&f, cells) in &self.frames {
            for (c, &v) in cells.iter().enumerate() {
                if best.is_none_or(|(b, _, _)| v > b) {
                    best = Some((v, f, c));
                }
            }
        }
        best.map(|(_, f, c)| (f, c / self.cols, c % self.cols))
    }
}

/// Adds token values `values` of group `group` of `place` to the heats.
pub(crate) fn place_tokens(
    heats: &mut Vec<Heat>,
    place: &TokenPlace,
    group: usize,
    values: &[f64],
) {
    let mut heat = |input: &str, rows: usize, cols: usize| -> usize {
        match heats
            .iter()
            .position(|h| h.input == input && h.rows == rows && h.cols == cols)
        {
            Some(i) => i,
            None => {
                heats.push(Heat::new(input, rows, cols));
                heats.len() - 1
            }
        }
    };
    match place {
        TokenPlace::PerFrame {
            input,
            rows,
            cols,
            lead,
            ..
        } => {
            let h = heat(input, *rows, *cols);
            for (cell, &v) in values.iter().skip(*lead).enumerate() {
                heats[h].add(group, cell, v);
            }
        }
        TokenPlace::PerCell {
            input,
            rows,
            cols,
            lead,
            ..
        } => {
            let h = heat(input, *rows, *cols);
            // A lead position (a CLS token) has no cell to paint.
            let Some(cell) = group.checked_sub(*lead) else {
                return;
            };
            for (frame, &v) in values.iter().enumerate() {
                heats[h].add(frame, cell, v);
            }
        }
        TokenPlace::Frame {
            input,
            frame,
            rows,
            cols,
        } => {
            let h = heat(input, *rows, *cols);
            for (cell, &v) in values.iter().enumerate() {
                heats[h].add(*frame, cell, v);
            }
        }
        TokenPlace::Steps { input, span } => {
            let h = heat(input, 1, 1);
            let span = (*span).max(1);
            for (s, &v) in values.iter().enumerate() {
                for step in s..s + span {
                    heats[h].add(step, 0, v / span as f64);
                }
            }
        }
        TokenPlace::SlicePairs {
            frame,
            vision,
            tactile,
        } => {
            let hv = heat("vision", vision.0, vision.1);
            let ht = heat("tactile", tactile.0, tactile.1);
            let cols = vision.1 * tactile.1;
            for (k, &v) in values.iter().enumerate() {
                let (i, j) = (k / cols, k % cols);
                let vis = (i / tactile.0) * vision.1 + j / tactile.1;
                let tac = (i % tactile.0) * tactile.1 + j % tactile.1;
                heats[hv].add(*frame, vis, v);
                heats[ht].add(*frame, tac, v);
            }
        }
    }
}

/// The attention each key token of `map` receives, averaged over the
/// queries of its group, on the keys' input(s). None where the keys are
/// not placed.
pub fn received(map: &HostMap) -> Option<Vec<Heat>> {
    let keys = map.keys.as_ref()?;
    let mut heats = Vec::new();
    for g in 0..map.groups {
        let col_means: Vec<f64> = (0..map.lk)
            .map(|j| (0..map.lq).map(|i| map.at(g, i, j)).sum::<f64>() / map.lq.max(1) as f64)
            .collect();
        place_tokens(&mut heats, keys, g, &col_means);
    }
    Some(heats)
}

/// Grad-CAM (Selvaraju et al. 2017) of maps `A` `[N, C, h, w]` and the
/// gradient `G` of the class score with respect to them (both row-major):
/// per map n, ReLU(sum_k alpha_k A_k) with alpha_k the mean of G_k over the
/// grid. Returns `[N][h w]`.
pub fn grad_cam(maps: &[f32], grads: &[f32], dims: [usize; 4]) -> Vec<Vec<f64>> {
    let [n, c, h, w] = dims;
    let cells = h * w;
    (0..n)
        .map(|g| {
            let mut cam = vec![0.0f64; cells];
            for k in 0..c {
                let at = (g * c + k) * cells;
                let grad = &grads[at..at + cells];
                let alpha = grad.iter().map(|&v| v as f64).sum::<f64>() / cells.max(1) as f64;
                for (out, &a) in cam.iter_mut().zip(&maps[at..at + cells]) {
                    *out += alpha * a as f64;
                }
            }
            cam.iter_mut().for_each(|v| *v = v.max(0.0));
            cam
        })
        .collect()
}

/// The strongest channel of feature maps `[N, C, h, w]` (row-major): the
/// one with the largest mean magnitude over every map and cell, as VTFSA's
/// Fig. 8 shows one channel a modality. Returns the channel and its
/// magnitudes `[N][h w]`.
pub fn strongest_channel(maps: &[f32], dims: [usize; 4]) -> (usize, Vec<Vec<f64>>) {
    let [n, c, h, w] = dims;
    let cells = h * w;
    let plane = |g: usize, k: usize| &maps[(g * c + k) * cells..][..cells];
    let strength = |k: usize| -> f64 {
        (0..n)
            .map(|g| plane(g, k).iter().map(|v| v.abs() as f64).sum::<f64>())
            .sum()
    };
    let best = (0..c)
        .max_by(|&a, &b| strength(a).total_cmp(&strength(b)))
        .unwrap_or(0);
    let values = (0..n)
        .map(|g| plane(g, best).iter().map(|v| v.abs() as f64).collect())
        .collect();
    (best, values)
}

/// A stream's tokens in rollout: `frames x (lead + rows x cols)`,
/// frame-major, each frame's `lead` tokens (CLS) first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Grid {
    frames: usize,
    rows: usize,
    cols: usize,
    lead: usize,
}

impl Grid {
    fn of(place: &TokenPlace) -> Option<(String, Grid)> {
        match place {
            TokenPlace::PerFrame {
                input,
                frames,
                rows,
                cols,
                lead,
            }
            | TokenPlace::PerCell {
                input,
                frames,
                rows,
                cols,
                lead,
            } => Some((
                input.clone(),
                Grid {
                    frames: *frames,
                    rows: *rows,
                    cols: *cols,
                    lead: *lead,
                },
            )),
            _ => None,
        }
    }
    /// Tokens of one frame.
    fn per_frame(&self) -> usize {
        self.lead + self.rows * self.cols
    }
    fn tokens(&self) -> usize {
        self.frames * self.per_frame()
    }
}

/// Token `i` of group `g` of `place` as an index into its stream's vector.
fn token_index(place: &TokenPlace, g: usize, i: usize) -> usize {
    match place {
        TokenPlace::PerCell {
            rows, cols, lead, ..
        } => i * (lead + rows * cols) + g,
        TokenPlace::PerFrame {
            rows, cols, lead, ..
        } => g * (lead + rows * cols) + i,
        _ => unreachable!("rollout checks placements first"),
    }
}

/// Relevance on a coarse grid passed to the finer grid it was merged from.
fn refine(r: &[f64], from: Grid, to: Grid) -> Result<Vec<f64>, String> {
    // One 2x2 merge (ceil(n / 2)) or none along each axis; anything else is
    // not a merge this rule knows.
    let factor = |fine: usize, coarse: usize| -> Option<usize> {
        match coarse {
            c if c == fine => Some(1),
            c if c == fine.div_ceil(2) && c > 0 => Some(2),
            _ => None,
        }
    };
    let (Some(fr), Some(fc)) = (factor(to.rows, from.rows), factor(to.cols, from.cols)) else {
        return Err(format!(
            "a {}x{} grid is not a merge of a {}x{} one",
            from.rows, from.cols, to.rows, to.cols
        ));
    };
    if from.frames != to.frames || from.lead != to.lead {
        return Err("frames or CLS tokens change between steps".into());
    }
    let parent = |row: usize, col: usize| (row / fr) * from.cols + col / fc;
    let mut children = vec![0usize; from.rows * from.cols];
    for row in 0..to.rows {
        for col in 0..to.cols {
            children[parent(row, col)] += 1;
        }
    }
    let lead = to.lead;
    let mut out = vec![0.0; to.tokens()];
    for f in 0..to.frames {
        let (fine, coarse) = (f * to.per_frame(), f * from.per_frame());
        out[fine..fine + lead].copy_from_slice(&r[coarse..coarse + lead]);
        for row in 0..to.rows {
            for col in 0..to.cols {
                let p = parent(row, col);
                out[fine + lead + row * to.cols + col] = r[coarse + lead + p] / children[p] as f64;
            }
        }
    }
    Ok(out)
}

/// A stream's name and its token grid.
type Placed = (String, Grid);

/// Relevance per stream: its current grid and row vector.
type Streams = BTreeMap<String, (Grid, Vec<f64>)>;

fn rollout_error(m: &str) -> HeatError {
    HeatError::Rollout(m.to_string())
}

/// The query and key streams of a map placed on grids.
fn placed(m: &HostMap) -> Result<(Placed, Placed), HeatError> {
    let q = m.queries.as_ref().and_then(Grid::of);
    let k = m.keys.as_ref().and_then(Grid::of);
    q.zip(k)
        .ok_or_else(|| rollout_error(&format!("{} is not placed on grids", m.name)))
}

fn targets(m: &HostMap) -> impl Iterator<Item = &String> {
    m.flow.iter().flat_map(|f| f.into.iter())
}

/// A readout of [`Outputs::readouts`](vitac_models::Outputs) on the host.
#[derive(Debug, Clone, PartialEq)]
pub struct HostReadout {
    pub after_step: usize,
    pub tokens: TokenPlace,
}

/// Adds `share` of relevance over the tokens `grid` the head reads: the CLS
/// tokens where the stream has them, else every token; an earlier relevance
/// of the stream on a coarser grid is refined to `grid` first.
fn inject(streams: &mut Streams, (name, grid): Placed, share: f64) -> Result<(), HeatError> {
    let entry = streams
        .entry(name.clone())
        .or_insert_with(|| (grid, vec![0.0; grid.tokens()]));
    if entry.0 != grid {
        entry.1 = refine(&entry.1, entry.0, grid)
            .map_err(|e| rollout_error(&format!("readout of {name}: {e}")))?;
        entry.0 = grid;
    }
    let read = |k: usize| grid.lead == 0 || k % grid.per_frame() < grid.lead;
    let count = (0..grid.tokens()).filter(|&k| read(k)).count().max(1);
    for (k, v) in entry.1.iter_mut().enumerate() {
        if read(k) {
            *v += share / count as f64;
        }
    }
    Ok(())
}

/// Rollout over maps that each carry a [`Flow`] and grid placements
/// (`PerFrame` / `PerCell`); the module doc states the rules. Relevance
/// enters at `readouts` (equal shares), or where there are none, at the
/// last grid of each stream (equal shares per stream). Returns one heat a
/// stream, on its first (finest) grid, CLS tokens left out; without CLS
/// tokens relevance sums to 1 over all.
pub fn flow_rollout(maps: &[HostMap], readouts: &[HostReadout]) -> Result<Vec<Heat>, HeatError> {
    let mut steps: BTreeMap<usize, Vec<&HostMap>> = BTreeMap::new();
    for m in maps {
        let flow = m
            .flow
            .as_ref()
            .ok_or_else(|| rollout_error("a map without a flow"))?;
        steps.entry(flow.step).or_default().push(m);
    }
    let mut entries: Vec<(usize, Placed)> = Vec::new();
    for r in readouts {
        let placed = Grid::of(&r.tokens).ok_or_else(|| rollout_error("a readout not on a grid"))?;
        entries.push((r.after_step, placed));
    }
    if entries.is_empty() {
        // The last grid of each stream.
        let mut last: BTreeMap<String, Grid> = BTreeMap::new();
        for m in steps.values().rev().flatten() {
            let (q, k) = placed(m)?;
            for (name, grid) in [q, k] {
                last.entry(name).or_insert(grid);
            }
        }
        entries = last.into_iter().map(|p| (usize::MAX, p)).collect();
    }
    if entries.is_empty() {
        return Err(rollout_error("no maps"));
    }
    let share = 1.0 / entries.len() as f64;
    entries.sort_by_key(|e| std::cmp::Reverse(e.0));
    let mut streams: Streams = BTreeMap::new();
    let mut pending = entries.into_iter().peekable();
    for (&k, step) in steps.iter().rev() {
        while let Some(entry) = pending.next_if(|e| e.0 >= k) {
            inject(&mut streams, entry.1, share)?;
        }
        back_through_step(&mut streams, step)?;
    }
    for entry in pending {
        inject(&mut streams, entry.1, share)?;
    }
    Ok(streams
        .into_iter()
        .map(|(name, (grid, r))| {
            let mut heat = Heat::new(&name, grid.rows, grid.cols);
            for f in 0..grid.frames {
                for c in 0..grid.rows * grid.cols {
                    heat.add(f, c, r[f * grid.per_frame() + grid.lead + c]);
                }
            }
            heat
        })
        .collect())
}

/// Relevance at a step's output -> at its input (the maps of one step).
fn back_through_step(streams: &mut Streams, step: &[&HostMap]) -> Result<(), HeatError> {
    // Every stream the step reads or writes, on the step's grid.
    for m in step {
        let (q, k) = placed(m)?;
        let written: Vec<Placed> = targets(m).map(|s| (s.clone(), q.1)).collect();
        for (name, grid) in [q, k].into_iter().chain(written) {
            // A stream no readout has reached yet holds no relevance.
            let (cur, r) = streams
                .entry(name)
                .or_insert_with(|| (grid, vec![0.0; grid.tokens()]));
            if *cur != grid {
                *r = refine(r, *cur, grid)
                    .map_err(|e| rollout_error(&format!("{}: {e}", m.name)))?;
                *cur = grid;
            }
        }
    }
    let mut into_count: BTreeMap<String, usize> = BTreeMap::new();
    for m in step {
        for s in targets(m) {
            *into_count.entry(s.clone()).or_default() += 1;
        }
    }
    let is_exact = |m: &&HostMap| m.flow.as_ref().is_some_and(|f| f.mixing == Mixing::Exact);
    let exact = step.iter().all(is_exact);
    if !exact && step.iter().any(is_exact) || exact && into_count.values().any(|&n| n > 1) {
        return Err(rollout_error(
            "a step mixes exact maps with attention, or has two exact maps into one stream",
        ));
    }
    let after: BTreeMap<String, Vec<f64>> = streams
        .iter()
        .map(|(n, (_, r))| (n.clone(), r.clone()))
        .collect();
    if exact {
        // The residual keeps what each query token's row leaves.
        for m in step {
            let queries = m.queries.as_ref().expect("placed");
            for target in targets(m) {
                let (_, r) = streams.get_mut(target).expect("placed streams exist");
                for g in 0..m.groups {
                    for i in 0..m.lq {
                        let taken: f64 = (0..m.lk).map(|j| m.at(g, i, j)).sum();
                        r[token_index(queries, g, i)] -=
                            taken * after[target][token_index(queries, g, i)];
                    }
                }
            }
        }
    } else {
        // The residual keeps half of each written stream's relevance ...
        for name in into_count.keys() {
            if let Some((_, r)) = streams.get_mut(name) {
                r.iter_mut().for_each(|v| *v *= 0.5);
            }
        }
    }
    // ... and each map gives its share (exact: its rows) to its keys.
    for m in step {
        let (queries, keys) = (m.queries.as_ref(), m.keys.as_ref());
        let (Some(queries), Some(keys)) = (queries, keys) else {
            continue;
        };
        let key_stream = placed(m)?.1 .0;
        for target in targets(m) {
            let weight = if exact {
                1.0
            } else {
                0.5 / into_count[target] as f64
            };
            let from = &after[target];
            let (_, r) = streams.get_mut(&key_stream).expect("placed streams exist");
            for g in 0..m.groups {
                for i in 0..m.lq {
                    let w = weight * from[token_index(queries, g, i)];
                    if w == 0.0 {
                        continue;
                    }
                    for j in 0..m.lk {
                        r[token_index(keys, g, j)] += w * m.at(g, i, j);
                    }
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::rollout::{layer_step, relevance, rollout};
    use super::*;

    fn grid(input: &str, frames: usize, rows: usize, cols: usize) -> TokenPlace {
        TokenPlace::PerFrame {
            input: input.into(),
            frames,
            rows,
            cols,
            lead: 0,
        }
    }

    /// A map of one sample: `heads[h]` is `[groups * lq * lk]`.
    fn map(
        name: &str,
        q: TokenPlace,
        k: TokenPlace,
        dims: [usize; 3],
        heads: &[Vec<f32>],
    ) -> HostMap {
        let [groups, lq, lk] = dims;
        let mut values = Vec::new();
        for g in 0..groups {
            for h in heads {
                values.extend_from_slice(&h[g * lq * lk..][..lq * lk]);
            }
        }
        let shell = HostMap {
            name: name.into(),
            heads: heads.len(),
            groups,
            lq,
            lk,
            mean: vec![],
            queries: Some(q),
            keys: Some(k),
            flow: None,
        };
        HostMap::from_values(shell, &values).unwrap()
    }

    fn flowing(mut m: HostMap, step: usize, into: &[&str]) -> HostMap {
        m.flow = Some(Flow {
            step,
            into: into.iter().map(|s| s.to_string()).collect(),
            mixing: Mixing::Attention,
        });
        m
    }

    fn close(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    /// One stream, two self-attention layers: the flow rollout equals the
    /// matrix rollout's relevance (A_2 A_1 with 0.5 A + 0.5 I, column means).
    #[test]
    fn a_self_attention_chain_rolls_out_as_the_matrix_product() {
        let g = grid("tactile", 1, 1, 3);
        #[rustfmt::skip]
        let l1 = [vec![0.2, 0.5, 0.3, 0.1, 0.1, 0.8, 0.6, 0.2, 0.2],
                  vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.5, 0.5, 0.0]];
        let l2 = [vec![0.3, 0.3, 0.4, 0.9, 0.05, 0.05, 0.0, 0.0, 1.0]];
        let maps = [
            flowing(
                map("l1", g.clone(), g.clone(), [1, 3, 3], &l1),
                0,
                &["tactile"],
            ),
            flowing(
                map("l2", g.clone(), g.clone(), [1, 3, 3], &l2),
                1,
                &["tactile"],
            ),
        ];
        let heats = flow_rollout(&maps, &[]).unwrap();
        let want =
            relevance(&rollout(&[layer_step(&l1).unwrap(), layer_step(&l2).unwrap()]).unwrap());
        assert_eq!(heats.len(), 1);
        // f32 weights summed in another order: equal to float tolerance.
        let got = &heats[0].frames[&0];
        assert!(
            got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-7),
            "{got:?} vs {want:?}"
        );
    }

    /// STR-CMFNet's fusion step by hand: vision queries all attend tactile
    /// token 0, tactile queries all attend vision token 1, both contexts into
    /// both streams. Out: 1/4 a token. Back: each stream keeps half (1/8 a
    /// token); each map gives 0.5 / 2 of each target's relevance to its key:
    /// tactile 0 gets 2 targets x 2 queries x 1/4 x 1/4 = 1/4, as does vision 1.
    #[test]
    fn the_cross_modal_fusion_step_follows_the_hand_computation() {
        let (v, t) = (grid("vision", 1, 1, 2), grid("tactile", 1, 1, 2));
        let both = ["vision", "tactile"];
        let maps = [
            flowing(
                map(
                    "v<-t",
                    v.clone(),
                    t.clone(),
                    [1, 2, 2],
                    &[vec![1.0, 0.0, 1.0, 0.0]],
                ),
                0,
                &both,
            ),
            flowing(
                map(
                    "t<-v",
                    t.clone(),
                    v.clone(),
                    [1, 2, 2],
                    &[vec![0.0, 1.0, 0.0, 1.0]],
                ),
                0,
                &both,
            ),
        ];
        let heats = flow_rollout(&maps, &[]).unwrap();
        let of = |input: &str| heats.iter().find(|h| h.input == input).unwrap().frames[&0].clone();
        assert!(close(&of("vision"), &[0.125, 0.375]), "{:?}", of("vision"));
        assert!(
            close(&of("tactile"), &[0.375, 0.125]),
            "{:?}",
            of("tactile")
        );
    }

    /// A 3 x 3 grid merged to 2 x 2 (ceil): coarse cell (0, 0) has 4
    /// children, (0, 1) 2, (1, 1) 1; identity attention leaves the coarse
    /// relevance (1/4 each) to split in those shares.
    #[test]
    fn a_patch_merge_passes_relevance_to_its_children_in_equal_shares() {
        let fine = grid("vision", 1, 3, 3);
        let coarse = grid("vision", 1, 2, 2);
        let eye = |n: usize| -> Vec<f32> {
            (0..n * n)
                .map(|k| if k / n == k % n { 1.0 } else { 0.0 })
                .collect()
        };
        let maps = [
            flowing(
                map("fine", fine.clone(), fine, [1, 9, 9], &[eye(9)]),
                0,
                &["vision"],
            ),
            flowing(
                map("coarse", coarse.clone(), coarse, [1, 4, 4], &[eye(4)]),
                1,
                &["vision"],
            ),
        ];
        let heats = flow_rollout(&maps, &[]).unwrap();
        let r = &heats[0].frames[&0];
        #[rustfmt::skip]
        let want = [1.0 / 16.0, 1.0 / 16.0, 1.0 / 8.0,
                    1.0 / 16.0, 1.0 / 16.0, 1.0 / 8.0,
                    1.0 / 8.0,  1.0 / 8.0,  1.0 / 4.0];
        assert!(close(r, &want), "{r:?}");
        assert!((heats[0].total() - 1.0).abs() < 1e-12);
    }

    /// Readouts at two stages: half the relevance enters the fine grid after
    /// step 0 (1/18 a token), half the coarse one after step 1 and reaches the
    /// fine grid in the merge's shares (half of the previous test's values).
    #[test]
    fn readouts_at_two_stages_share_the_relevance() {
        let fine = grid("vision", 1, 3, 3);
        let coarse = grid("vision", 1, 2, 2);
        let eye = |n: usize| -> Vec<f32> {
            (0..n * n)
                .map(|k| if k / n == k % n { 1.0 } else { 0.0 })
                .collect()
        };
        let maps = [
            flowing(
                map("fine", fine.clone(), fine.clone(), [1, 9, 9], &[eye(9)]),
                0,
                &["vision"],
            ),
            flowing(
                map(
                    "coarse",
                    coarse.clone(),
                    coarse.clone(),
                    [1, 4, 4],
                    &[eye(4)],
                ),
                1,
                &["vision"],
            ),
        ];
        let readouts = [
            HostReadout {
                after_step: 0,
                tokens: fine,
            },
            HostReadout {
                after_step: 1,
                tokens: coarse,
            },
        ];
        let heats = flow_rollout(&maps, &readouts).unwrap();
        let r = &heats[0].frames[&0];
        let merged = [
            1.0 / 16.0,
            1.0 / 16.0,
            1.0 / 8.0,
            1.0 / 16.0,
            1.0 / 16.0,
            1.0 / 8.0,
            1.0 / 8.0,
            1.0 / 8.0,
            1.0 / 4.0,
        ];
        let want: Vec<f64> = merged.iter().map(|m| 1.0 / 18.0 + 0.5 * m).collect();
        assert!(close(r, &want), "{r:?}");
        // A grid that is not one merge of the next (6 -> 2) is refused.
        let six = grid("vision", 1, 6, 6);
        let two = grid("vision", 1, 2, 2);
        let maps = [
            flowing(
                map("six", six.clone(), six, [1, 36, 36], &[eye(36)]),
                0,
                &["vision"],
            ),
            flowing(
                map("two", two.clone(), two, [1, 4, 4], &[eye(4)]),
                1,
                &["vision"],
            ),
        ];
        assert!(flow_rollout(&maps, &[]).is_err());
    }

    /// An exact same-place map with shares 0.2 and 0.6 (gates 0.25 and 1.5):
    /// vision keeps 0.8 and 0.4 of its relevance (1/4 a token), tactile gets
    /// the rest on top of its own (0.25 + 0.05, 0.25 + 0.15).
    #[test]
    fn an_exact_map_moves_its_row_shares_and_keeps_the_rest() {
        let (v, t) = (grid("vision", 1, 1, 2), grid("tactile", 1, 1, 2));
        let mut m = map("frm", v, t, [1, 2, 2], &[vec![0.2, 0.0, 0.0, 0.6]]);
        m.flow = Some(Flow {
            step: 0,
            into: vec!["vision".into()],
            mixing: Mixing::Exact,
        });
        let heats = flow_rollout(&[m], &[]).unwrap();
        let of = |input: &str| heats.iter().find(|h| h.input == input).unwrap().frames[&0].clone();
        // f32 shares: equal to float tolerance.
        let near = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-7);
        assert!(near(&of("vision"), &[0.2, 0.1]), "{:?}", of("vision"));
        assert!(near(&of("tactile"), &[0.3, 0.4]), "{:?}", of("tactile"));
    }

    /// Attention forced onto one patch: every query of every frame attends
    /// cell (1, 2) of a 3 x 4 grid. Received attention and the rollout both
    /// peak there; time maps (per cell) forced onto frame 1 put the rollout's
    /// peak in frame 1.
    #[test]
    fn attention_forced_onto_one_patch_peaks_there() {
        let (frames, rows, cols) = (3, 3, 4);
        let cells = rows * cols;
        let g = grid("tactile", frames, rows, cols);
        let onto = |n: usize, target: usize, groups: usize| -> Vec<f32> {
            (0..groups * n * n)
                .map(|k| if k % n == target { 1.0 } else { 0.0 })
                .collect()
        };
        let space = map(
            "space",
            g.clone(),
            g.clone(),
            [frames, cells, cells],
            &[onto(cells, 6, frames)],
        );
        let heats = received(&space).unwrap();
        assert_eq!(heats[0].peak().map(|(_, r, c)| (r, c)), Some((1, 2)));
        assert!(heats[0].frames.values().all(|f| (f[6] - 1.0).abs() < 1e-12));
        let per_cell = TokenPlace::PerCell {
            input: "tactile".into(),
            frames,
            rows,
            cols,
            lead: 0,
        };
        let time = map(
            "time",
            per_cell.clone(),
            per_cell,
            [cells, frames, frames],
            &[onto(frames, 1, cells)],
        );
        let time_heat = received(&time).unwrap();
        assert_eq!(time_heat[0].peak().map(|(f, _, _)| f), Some(1));
        let rolled = flow_rollout(
            &[
                flowing(space, 0, &["tactile"]),
                flowing(time, 1, &["tactile"]),
            ],
            &[],
        )
        .unwrap();
        assert_eq!(rolled[0].peak(), Some((1, 1, 2)));
        assert!((rolled[0].total() - 1.0).abs() < 1e-12);
    }

    /// Placements by hand: a Conv1D of kernel 2 spreads token s over steps s
    /// and s + 1; slice pairs send token (i, j) of a (2 x 1) x (1 x 2) grid to
    /// visual cell (i / 1, j / 2) and tactile cell (i % 1, j % 2).
    #[test]
    fn steps_and_slice_pairs_place_tokens_by_hand() {
        let steps = TokenPlace::Steps {
            input: "tactile".into(),
            span: 2,
        };
        let mut heats = Vec::new();
        place_tokens(&mut heats, &steps, 0, &[0.2, 0.8]);
        let per_step: Vec<f64> = heats[0].frames.values().map(|c| c[0]).collect();
        assert!(close(&per_step, &[0.1, 0.5, 0.4]), "{per_step:?}");
        let pairs = TokenPlace::SlicePairs {
            frame: 1,
            vision: (2, 1),
            tactile: (1, 2),
        };
        let mut heats = Vec::new();
        // Grid 2 x 2: token k = 2 i + j.
        place_tokens(&mut heats, &pairs, 0, &[1.0, 2.0, 4.0, 8.0]);
        let of = |input: &str| heats.iter().find(|h| h.input == input).unwrap().frames[&1].clone();
        assert!(close(&of("vision"), &[3.0, 12.0]), "{:?}", of("vision"));
        assert!(close(&of("tactile"), &[5.0, 10.0]), "{:?}", of("tactile"));
    }

    /// Two channels on a 1 x 2 grid: A_0 = (1, 0), A_1 = (0, 2); gradients
    /// with means alpha = (0.5, -1): cam = ReLU(0.5 (1, 0) - (0, 2)) = (0.5, 0).
    #[test]
    fn grad_cam_weights_channels_by_their_mean_gradient() {
        let maps = [1.0, 0.0, 0.0, 2.0];
        let grads = [1.0, 0.0, -1.0, -1.0];
        assert_eq!(grad_cam(&maps, &grads, [1, 2, 1, 2]), vec![vec![0.5, 0.0]]);
    }

    /// Channel 1 has the larger mean magnitude (|-3| + 1 against 1 + 1).
    #[test]
    fn the_strongest_channel_is_the_largest_mean_magnitude() {
        let maps = [1.0, 1.0, -3.0, 1.0];
        let (k, v) = strongest_channel(&maps, [1, 2, 1, 2]);
        assert_eq!((k, v), (1, vec![vec![3.0, 1.0]]));
    }

    /// `SlicePairs` against VTFSA's own slice concatenation: on a 2 x 3
    /// visual and 4 x 5 tactile grid whose cells hold their own indices,
    /// every token's placement names the cells its channels came from.
    #[test]
    fn slice_pairs_place_each_token_where_vtfsas_concatenation_took_it() {
        use vitac_models::burn::tensor::{Device, Tensor};
        use vitac_models::models::vtfsa::slice_concat;
        let device = Device::flex();
        let (vision, tactile) = ((2, 3), (4, 5));
        let index = |n: usize, (r, c): (usize, usize)| {
            let v: Vec<f32> = (0..n).map(|k| k as f32).collect();
            Tensor::<1>::from_floats(v.as_slice(), &device).reshape([1, 1, r, c])
        };
        let m = slice_concat(index(6, vision), index(20, tactile)); // [1, 2, 8, 15]
        let cells: Vec<f32> = m.into_data().try_to_vec::<f32>().unwrap();
        let n = 8 * 15;
        let pairs = TokenPlace::SlicePairs {
            frame: 0,
            vision,
            tactile,
        };
        for k in 0..n {
            let mut heats = Vec::new();
            let mut one = vec![0.0; n];
            one[k] = 1.0;
            place_tokens(&mut heats, &pairs, 0, &one);
            let at = |input: &str| {
                let h = heats.iter().find(|h| h.input == input).unwrap();
                h.frames[&0].iter().position(|&v| v == 1.0).unwrap() as f32
            };
            assert_eq!(at("vision"), cells[k], "token {k}");
            assert_eq!(at("tactile"), cells[n + k], "token {k}");
        }
    }

    /// A frame's CLS token as lead: the rollout starts on it, and its
    /// attention onto patch b gives b half the relevance (the residual keeps
    /// the other half on the CLS, which is not painted); the received
    /// attention leaves the CLS column out.
    #[test]
    fn a_cls_lead_token_starts_the_rollout_and_is_not_painted() {
        let g = TokenPlace::PerFrame {
            input: "vision".into(),
            frames: 1,
            rows: 1,
            cols: 2,
            lead: 1,
        };
        #[rustfmt::skip]
        let a = vec![0.0, 0.0, 1.0,
                     0.0, 1.0, 0.0,
                     0.0, 0.0, 1.0];
        let m = flowing(map("cls", g.clone(), g, [1, 3, 3], &[a]), 0, &["vision"]);
        let heats = flow_rollout(std::slice::from_ref(&m), &[]).unwrap();
        assert!(
            close(&heats[0].frames[&0], &[0.0, 0.5]),
            "{:?}",
            heats[0].frames
        );
        let got = received(&m).unwrap();
        assert!(
            close(&got[0].frames[&0], &[1.0 / 3.0, 2.0 / 3.0]),
            "{:?}",
            got[0].frames
        );
    }

    #[test]
    fn maps_that_disagree_with_their_placement_are_refused() {
        let shell = HostMap {
            name: "m".into(),
            heads: 1,
            groups: 2,
            lq: 1,
            lk: 1,
            mean: vec![],
            queries: Some(grid("vision", 3, 1, 1)),
            keys: Some(grid("vision", 3, 1, 1)),
            flow: None,
        };
        let e = HostMap::from_values(shell.clone(), &[1.0, 1.0]).unwrap_err();
        assert!(e.to_string().contains("2 maps for one sample"), "{e}");
        assert!(HostMap::from_values(shell, &[1.0]).is_err());
        // A rollout needs flows.
        let m = map(
            "x",
            grid("v", 1, 1, 1),
            grid("v", 1, 1, 1),
            [1, 1, 1],
            &[vec![1.0]],
        );
        assert!(flow_rollout(&[m], &[]).is_err());
    }
}

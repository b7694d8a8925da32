//! What defines a training run (`config.json`): the model, the recipe, the
//! split, what selects the best checkpoint, and the normalisation statistics
//! the run computed on its training part.

use serde::{Deserialize, Serialize};
use vitac_data::prep::Augment;
use vitac_models::ModelConfig;

use crate::batch::Normalisation;

/// Which validation figure picks the best checkpoint and drives early stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// Lowest validation loss: smooth, where accuracy on a few hundred
    /// clips moves in steps of several tenths of a percent with the noise.
    #[default]
    ValLoss,
    /// Highest validation accuracy (ties: lower loss).
    ValAccuracy,
    /// Highest validation macro F1 (ties: lower loss): for rare classes
    /// (slip steps), where accuracy rewards never predicting them.
    ValMacroF1,
}

impl Selection {
    /// Whether (score, loss) of an epoch beats the best so far; the score is
    /// the accuracy, or the macro F1 for `ValMacroF1`.
    pub fn improves(
        self,
        (accuracy, loss): (f64, f64),
        best_accuracy: f64,
        best_loss: f64,
    ) -> bool {
        match self {
            Selection::ValLoss => loss < best_loss,
            Selection::ValAccuracy | Selection::ValMacroF1 => {
                accuracy > best_accuracy + 1e-12
                    || ((accuracy - best_accuracy).abs() <= 1e-12 && loss < best_loss)
            }
        }
    }
}

/// How episodes are divided into train / val / test. Windows of one episode
/// always stay in its part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum SplitKind {
    /// Stratified by a head's episode label (None: the first head).
    Stratified {
        #[serde(default)]
        head: Option<String>,
        val: f64,
        test: f64,
    },
    /// Whole objects held out (grasp outcome on unseen objects).
    HeldOutObjects {
        val_objects: usize,
        test_objects: usize,
    },
    /// Every object in every part, each object's episodes split on their own
    /// (recognition, as VTN's 40 / 10 per object).
    WithinObject { val: f64, test: f64 },
}

impl Default for SplitKind {
    fn default() -> Self {
        SplitKind::Stratified {
            head: None,
            val: 0.15,
            test: 0.2,
        }
    }
}

/// The optimiser of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum OptimizerKind {
    /// AdamW with the run's weight decay (the engine's default).
    #[default]
    AdamW,
    /// SGD with momentum, the run's weight decay as an L2 penalty (VTN's).
    Sgd { momentum: f64 },
}

/// One stage of a staged schedule (VTFSA's, for encoders with imported
/// weights): a constant learning rate for `epochs` epochs, with the named
/// parts of the model frozen (`vitac models` lists each model's parts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stage {
    pub epochs: usize,
    pub lr: f64,
    #[serde(default)]
    pub frozen: Vec<String>,
    /// (from, to): parts whose weights are copied when the stage starts
    /// (VTN: the judgers' CNNs into the recognition branches).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub copy: Vec<(String, String)>,
}

impl std::str::FromStr for Stage {
    type Err = String;
    /// `EPOCHS,LR[,frozen=PART+PART][,copy=FROM>TO+FROM>TO]`, e.g.
    /// `10,1e-3,frozen=encoders`, or VTN's second stage
    /// `30,1e-2,frozen=judgers,copy=vision_judger.cnn>vision_branch`.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || {
            format!("stage {s:?}: expected EPOCHS,LR[,frozen=PART+PART][,copy=FROM>TO+...], e.g. 10,1e-3,frozen=encoders")
        };
        let mut fields = s.split(',');
        let epochs = fields
            .next()
            .and_then(|f| f.trim().parse().ok())
            .ok_or_else(bad)?;
        let lr = fields
            .next()
            .and_then(|f| f.trim().parse().ok())
            .ok_or_else(bad)?;
        let list = |v: &str| -> Vec<String> {
            v.split('+')
                .map(|p| p.trim().to_string())
                .filter(|p| !p.is_empty())
                .collect()
        };
        let (mut frozen, mut copy) = (vec![], vec![]);
        for field in fields {
            let field = field.trim();
            if let Some(v) = field.strip_prefix("frozen=") {
                frozen = list(v);
            } else if let Some(v) = field.strip_prefix("copy=") {
                for pair in list(v) {
                    let (from, to) = pair.split_once('>').ok_or_else(bad)?;
                    copy.push((from.trim().to_string(), to.trim().to_string()));
                }
            } else {
                return Err(bad());
            }
        }
        Ok(Stage {
            epochs,
            lr,
            frozen,
            copy,
        })
    }
}

/// Everything that defines a training run (stored as `config.json` in the run folder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub epochs: usize,
    pub batch_size: usize,
    /// Peak learning rate (AdamW; 1e-4 in the STR-CMFNet paper).
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_epochs: usize,
    /// Final learning rate of the cosine decay, as a fraction of `lr`.
    pub min_lr_ratio: f64,
    /// Stop after this many epochs without a better validation figure (0: never).
    pub patience: usize,
    pub seed: u64,
    /// Training-time augmentation (None: off).
    pub augment: Option<Augment>,
    /// Gradient-norm clipping (None: off).
    pub grad_clip: Option<f32>,
    #[serde(default)]
    pub split: SplitKind,
    /// Seed of the split (None: `seed`). Fixing it lets runs of several
    /// training seeds, and of several models, share one split, so their test
    /// predictions pair episode by episode.
    #[serde(default)]
    pub split_seed: Option<u64>,
    #[serde(default)]
    pub selection: Selection,
    /// The head whose figures select the best checkpoint (None: the total
    /// loss for `val-loss`, the first head for `val-accuracy`).
    #[serde(default)]
    pub select_head: Option<String>,
    #[serde(default)]
    pub optimizer: OptimizerKind,
    /// A staged schedule (empty: one stage, everything trainable, under the
    /// warm-up and cosine schedule); `epochs` is then the stages' sum.
    #[serde(default)]
    pub stages: Vec<Stage>,
    /// Standardisation of the task's normalised inputs, computed on the
    /// training part when the run starts (eval and predict reuse it).
    #[serde(default)]
    pub norm: Normalisation,
}

impl TrainConfig {
    /// Defaults of the STR-CMFNet paper's recipe around a model config.
    pub fn new(model: ModelConfig) -> Self {
        let d = model.train_defaults();
        let mut c = Self::engine_defaults(model);
        c.lr = d.lr.unwrap_or(c.lr);
        c.batch_size = d.batch_size.unwrap_or(c.batch_size);
        c.weight_decay = d.weight_decay.unwrap_or(c.weight_decay);
        if d.select_macro_f1 {
            c.selection = Selection::ValMacroF1;
        }
        if let Some(momentum) = d.sgd_momentum {
            c.optimizer = OptimizerKind::Sgd { momentum };
        }
        c
    }

    fn engine_defaults(model: ModelConfig) -> Self {
        TrainConfig {
            model,
            epochs: 30,
            batch_size: 8,
            lr: 1e-4,
            weight_decay: 0.01,
            warmup_epochs: 1,
            min_lr_ratio: 0.05,
            patience: 8,
            seed: 0,
            augment: Some(Augment::default()),
            grad_clip: Some(1.0),
            split: SplitKind::default(),
            split_seed: None,
            selection: Selection::ValLoss,
            select_head: None,
            stages: vec![],
            optimizer: OptimizerKind::AdamW,
            norm: Normalisation::new(),
        }
    }

    /// The stage epoch `epoch` (from 0) belongs to (None: no stages).
    pub fn stage_at(&self, epoch: usize) -> Option<&Stage> {
        let mut end = 0;
        self.stages.iter().find(|st| {
            end += st.epochs;
            epoch < end
        })
    }

    /// The stage that starts at epoch `epoch` (from 0), if one does.
    pub fn stage_starting_at(&self, epoch: usize) -> Option<&Stage> {
        let mut start = 0;
        for st in &self.stages {
            if start == epoch {
                return Some(st);
            }
            start += st.epochs;
        }
        None
    }

    /// Learning rate at optimizer step `step`: the stage's, or linear
    /// warm-up then cosine decay.
    pub fn lr_at(&self, step: usize, steps_per_epoch: usize) -> f64 {
        if let Some(stage) = self.stage_at(step / steps_per_epoch.max(1)) {
            return stage.lr;
        }
        let warm = self.warmup_epochs * steps_per_epoch;
        let total = (self.epochs * steps_per_epoch).max(1);
        if step < warm {
            return self.lr * (step + 1) as f64 / warm as f64;
        }
        let p = ((step - warm) as f64 / (total - warm).max(1) as f64).min(1.0);
        let floor = self.lr * self.min_lr_ratio;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
    }

    /// Checks that every standardised input has its statistics (a run
    /// folder from another version of vitac may lack them).
    pub fn check_norm(&self) -> Result<(), String> {
        for input in self.model.task().inputs.iter().filter(|i| i.normalised()) {
            if !self.norm.contains_key(&input.name) {
                return Err(format!(
                    "the run stores no normalisation statistics for input {:?} (made by another version of vitac?); train it again",
                    input.name
                ));
            }
        }
        Ok(())
    }

    /// Checks the recipe and that `select_head` names a head of the task.
    pub fn validate(&self) -> Result<(), String> {
        if self.batch_size == 0 {
            return Err("batch_size must be at least 1".into());
        }
        if self.epochs == 0 {
            return Err("epochs must be at least 1".into());
        }
        if !self.stages.is_empty() {
            let sum: usize = self.stages.iter().map(|st| st.epochs).sum();
            if sum != self.epochs {
                return Err(format!(
                    "the stages last {sum} epochs but the run {}; set epochs to their sum",
                    self.epochs
                ));
            }
            let parts = self.model.parts();
            for st in &self.stages {
                if st.epochs == 0 || !(st.lr.is_finite() && st.lr > 0.0) {
                    return Err(format!(
                        "a stage needs epochs >= 1 and a positive lr, found {st:?}"
                    ));
                }
                if let Some(bad) = st.frozen.iter().find(|p| !parts.contains(&p.as_str())) {
                    return Err(format!(
                        "{} has no part {bad:?} to freeze; its parts: {}",
                        self.model.name(),
                        if parts.is_empty() {
                            "none".to_string()
                        } else {
                            parts.join(", ")
                        }
                    ));
                }
            }
        }
        if let SplitKind::Stratified { val, test, .. } | SplitKind::WithinObject { val, test } =
            &self.split
        {
            let ok = |f: f64| f.is_finite() && (0.0..1.0).contains(&f);
            if !(ok(*val) && ok(*test) && val + test < 1.0) {
                return Err(format!(
                    "validation and test fractions must be in [0, 1) with a sum below 1, found {val} and {test}"
                ));
            }
        }
        let task = self.model.task();
        for name in [
            self.select_head.as_ref(),
            match &self.split {
                SplitKind::Stratified { head, .. } => head.as_ref(),
                _ => None,
            },
        ]
        .into_iter()
        .flatten()
        {
            if task.head_index(name).is_none() {
                let heads: Vec<&str> = task.heads.iter().map(|h| h.name.as_str()).collect();
                return Err(format!(
                    "no head named {name:?}; the model's heads: {}",
                    heads.join(", ")
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_s_recipe_sets_the_optimiser() {
        let vtn = TrainConfig::new(ModelConfig::preset("vtn", "paper").unwrap());
        assert_eq!(vtn.optimizer, OptimizerKind::Sgd { momentum: 0.9 });
        assert_eq!((vtn.lr, vtn.batch_size, vtn.weight_decay), (1e-2, 8, 0.0));
        let vtfsa = TrainConfig::new(ModelConfig::preset("vtfsa", "small").unwrap());
        assert_eq!(vtfsa.optimizer, OptimizerKind::AdamW);
    }

    #[test]
    fn stages_set_the_learning_rate_and_are_checked_against_the_model() {
        let model = ModelConfig::preset("vtfsa", "micro").unwrap();
        let mut c = TrainConfig::new(model);
        c.stages = ["2,1e-3,frozen=encoders", "1,1e-4,frozen=fusion", "1,1e-5"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        assert!(c.validate().unwrap_err().contains("last 4 epochs"));
        c.epochs = 4;
        c.validate().unwrap();
        // 3 steps an epoch: steps 0-5 stage 1, 6-8 stage 2, 9-11 stage 3.
        let lrs: Vec<f64> = [0, 5, 6, 8, 9, 11].iter().map(|&k| c.lr_at(k, 3)).collect();
        assert_eq!(lrs, [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5]);
        assert_eq!(c.stage_at(4), None);
        c.stages[1].frozen = vec!["head".into()];
        assert!(c
            .validate()
            .unwrap_err()
            .contains("its parts: encoders, fusion"));
        assert!("10,fast".parse::<Stage>().is_err());
        let st: Stage = "5,1e-2,frozen=judgers,copy=a.cnn>b+c>d".parse().unwrap();
        assert_eq!(st.frozen, ["judgers"]);
        assert_eq!(
            st.copy,
            [("a.cnn".into(), "b".into()), ("c".into(), "d".into())]
        );
        assert_eq!(c.stage_starting_at(2).map(|s| s.lr), Some(1e-4));
        assert_eq!(c.stage_starting_at(1), None);
        assert!("10,1e-3,encoders".parse::<Stage>().is_err());
    }

    #[test]
    fn selection_by_loss_and_by_accuracy_disagree_where_they_should() {
        // Best so far: 70 % at loss 0.80. A later epoch at 68 % and loss 0.75
        // is better by loss, worse by accuracy.
        assert!(Selection::ValLoss.improves((0.68, 0.75), 0.70, 0.80));
        assert!(!Selection::ValAccuracy.improves((0.68, 0.75), 0.70, 0.80));
        // Equal accuracy: the lower loss wins under both.
        assert!(Selection::ValAccuracy.improves((0.70, 0.79), 0.70, 0.80));
        assert!(Selection::ValLoss.improves((0.70, 0.79), 0.70, 0.80));
        // Higher accuracy at a higher loss: only accuracy selection takes it.
        assert!(Selection::ValAccuracy.improves((0.72, 0.85), 0.70, 0.80));
        assert!(!Selection::ValLoss.improves((0.72, 0.85), 0.70, 0.80));
    }
}

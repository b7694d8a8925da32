//! Probe of the Burn 0.22.1 API as vitac uses it (temporary; to be deleted).
//!
//! Run: `cargo run -p vitac-models --example burn_probe`

use std::time::Instant;

use burn::config::Config;
use burn::grad_clipping::GradientClippingConfig;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::nn::attention::{MhaInput, MultiHeadAttention, MultiHeadAttentionConfig};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::loss::CrossEntropyLossConfig;
use burn::nn::{
    Dropout, DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d,
};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::store::ModuleRecord;
use burn::tensor::activation::{gelu, relu, sigmoid, softmax};
use burn::tensor::{Bool, Device, Distribution, Int, Tensor, TensorData};

// ---------------------------------------------------------------- 1. modules

#[derive(Module, Debug)]
pub struct Block {
    pub fc: Linear,
    pub norm: LayerNorm,
}

#[derive(Module, Debug)]
pub struct Model {
    pub conv: Conv2d,
    pub blocks: Vec<Block>,
    pub extra: Option<Linear>,
    pub head: Linear,
    pub dropout: Dropout,
    /// SAGAN-style gamma, initialised to 0.
    pub gamma: Param<Tensor<1>>,
    /// A plain config value inside a module (primitives are allowed as constants).
    pub hidden: usize,
}

#[derive(Config, Debug)]
pub struct ModelConfig {
    #[config(default = 3)]
    pub in_channels: usize,
    #[config(default = 8)]
    pub hidden: usize,
    pub num_classes: usize,
    #[config(default = 2)]
    pub depth: usize,
    #[config(default = true)]
    pub extra: bool,
    #[config(default = 0.1)]
    pub dropout: f64,
}

impl ModelConfig {
    pub fn init(&self, device: &Device) -> Model {
        Model {
            conv: Conv2dConfig::new([self.in_channels, self.hidden], [3, 3])
                .with_padding(PaddingConfig2d::Same)
                .init(device),
            blocks: (0..self.depth)
                .map(|_| Block {
                    fc: LinearConfig::new(self.hidden, self.hidden).init(device),
                    norm: LayerNormConfig::new(self.hidden).init(device),
                })
                .collect(),
            extra: self
                .extra
                .then(|| LinearConfig::new(self.hidden, self.hidden).init(device)),
            head: LinearConfig::new(self.hidden, self.num_classes).init(device),
            dropout: DropoutConfig::new(self.dropout).init(),
            gamma: Param::from_tensor(Tensor::zeros([1], device)),
            hidden: self.hidden,
        }
    }
}

impl Model {
    /// x: [B, C, H, W] -> logits [B, classes]
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let f = relu(self.conv.forward(x)); // [B, hidden, H, W]
        let pooled: Tensor<2> = f.clone().mean_dims(&[2, 3]).flatten(1, 3); // [B, hidden]
        let mut h = pooled;
        for b in &self.blocks {
            h = b.norm.forward(h.clone() + gelu(b.fc.forward(h)));
        }
        if let Some(extra) = &self.extra {
            // residual scaled by a learnable gamma (starts at 0 -> identity)
            let g = self.gamma.val().unsqueeze::<2>(); // [1,1] broadcasts
            h = h.clone() + extra.forward(h) * g;
        }
        let h = self.dropout.forward(h);
        self.head.forward(h)
    }
}

// ---------------------------------------------------------------- 7. visitor / mapper

struct ParamLister {
    path: Vec<String>,
    out: Vec<(String, Vec<usize>)>,
}
impl ModuleVisitor for ParamLister {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out
            .push((self.path.join("."), param.lazy_shape().to_vec()));
    }
}

/// Multiply every float parameter by a scalar.
struct Scale(f32);
impl ModuleMapper for Scale {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let s = self.0;
        param.map(|t| t.mul_scalar(s))
    }
}

// ---------------------------------------------------------------- 9. transformer-ish block

#[derive(Module, Debug)]
pub struct TBlock {
    ln1: LayerNorm,
    attn: MultiHeadAttention,
    ln2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
}
impl TBlock {
    fn new(d: usize, heads: usize, device: &Device) -> Self {
        Self {
            ln1: LayerNormConfig::new(d).init(device),
            attn: MultiHeadAttentionConfig::new(d, heads)
                .with_dropout(0.0)
                .init(device),
            ln2: LayerNormConfig::new(d).init(device),
            ff1: LinearConfig::new(d, 4 * d).init(device),
            ff2: LinearConfig::new(4 * d, d).init(device),
        }
    }
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let h = self.ln1.forward(x.clone());
        let x = x + self.attn.forward(MhaInput::self_attn(h)).context;
        let h = self.ln2.forward(x.clone());
        x + self.ff2.forward(gelu(self.ff1.forward(h)))
    }
}

fn vec_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.try_into_vec_as::<f32>().unwrap()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn main() {
    let device = Device::flex();
    println!("device = {:?}, autodiff = {}", device, device.is_autodiff());

    // ------------------------------------------------------------ 2. tensor ops
    println!("\n== 2. tensors ==");
    let a = Tensor::<2>::from_data(
        TensorData::new(vec![1.0f32, 2., 3., 4., 5., 6.], [2, 3]),
        &device,
    );
    let b = Tensor::<2>::from_floats([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], &device);
    println!("a = {:?} dims {:?}", vec_f32(a.clone()), a.dims());
    println!("a@b = {:?}", vec_f32(a.clone().matmul(b.clone())));
    println!("reshape [3,2] = {:?}", vec_f32(a.clone().reshape([3, 2])));
    println!("reshape [-1] dims = {:?}", a.clone().reshape([-1]).dims());
    println!("swap_dims(0,1) = {:?}", vec_f32(a.clone().swap_dims(0, 1)));
    println!("transpose = {:?}", vec_f32(a.clone().transpose()));
    let c3 = a.clone().reshape([1, 2, 3]);
    println!(
        "permute [2,0,1] dims = {:?}",
        c3.clone().permute([2, 0, 1]).dims()
    );
    println!("softmax(dim 1) = {:?}", vec_f32(softmax(a.clone(), 1)));
    println!(
        "mean_dim(1) (keeps dim) = {:?} dims {:?}",
        vec_f32(a.clone().mean_dim(1)),
        a.clone().mean_dim(1).dims()
    );
    println!(
        "max_dim(0) (keeps dim) = {:?} dims {:?}",
        vec_f32(a.clone().max_dim(0)),
        a.clone().max_dim(0).dims()
    );
    println!(
        "sum_dim(1).squeeze_dim(1) dims = {:?}",
        a.clone().sum_dim(1).squeeze_dim::<1>(1).dims()
    );
    println!(
        "mean_dims(&[0,1]) = {:?}",
        vec_f32(a.clone().mean_dims(&[0, 1]))
    );
    println!("mean() (scalar rank1) = {:?}", vec_f32(a.clone().mean()));
    println!(
        "cat dim0 dims = {:?}",
        Tensor::cat(vec![a.clone(), a.clone()], 0).dims()
    );
    println!(
        "stack dims = {:?}",
        Tensor::stack::<3>(vec![a.clone(), a.clone()], 0).dims()
    );
    println!("sigmoid = {:?}", vec_f32(sigmoid(a.clone().neg())));
    println!("relu(a-3) = {:?}", vec_f32(relu(a.clone().sub_scalar(3.0))));
    println!("gelu = {:?}", vec_f32(gelu(a.clone())));
    println!(
        "slice [.., 1..3] = {:?}",
        vec_f32(a.clone().slice([0..2, 1..3]))
    );
    println!(
        "slice s![.., 1..] = {:?}",
        vec_f32(a.clone().slice(burn::prelude::s![.., 1..]))
    );
    println!("narrow(1, 1, 2) = {:?}", vec_f32(a.clone().narrow(1, 1, 2)));
    let col = Tensor::<2>::from_floats([[10.0], [100.0]], &device); // [2,1]
    println!(
        "broadcast mul [2,3]*[2,1] = {:?}",
        vec_f32(a.clone() * col.clone())
    );
    println!(
        "expand [2,1]->[2,3] = {:?}",
        vec_f32(col.clone().expand([2, 3]))
    );
    println!(
        "expand rank up [2,1]->[4,2,3] dims = {:?}",
        col.expand([4, 2, 3]).dims()
    );
    let mask: Tensor<2, Bool> = a.clone().greater_elem(3.5);
    println!(
        "mask_fill(a>3.5, -inf) = {:?}",
        vec_f32(a.clone().mask_fill(mask, f32::NEG_INFINITY))
    );
    let am: Tensor<2, Int> = a.clone().argmax(1);
    println!(
        "argmax(1) = {:?} (int dtype {:?})",
        am.clone().try_into_vec_as::<i64>().unwrap(),
        am.dtype()
    );
    let labels = Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 2, 1], [3]), &device);
    println!(
        "int from i64 vec = {:?} dtype {:?}",
        labels.clone().try_into_vec_as::<i64>().unwrap(),
        labels.dtype()
    );
    println!(
        "try_into_vec_as::<f32> = {:?}",
        a.clone().try_into_vec_as::<f32>().unwrap()
    );
    println!("into_scalar = {}", a.clone().sum().into_scalar::<f32>());
    let r = Tensor::<2>::random([2, 2], Distribution::Normal(0.0, 1.0), &device);
    println!("random normal = {:?}", vec_f32(r));

    // ------------------------------------------------------------ 1/7. module, num_params, visit
    println!("\n== 1/7. module ==");
    let cfg = ModelConfig::new(3);
    let model = cfg.init(&device);
    println!("num_params = {}", model.num_params());
    let mut lister = ParamLister {
        path: vec![],
        out: vec![],
    };
    model.visit(&mut lister);
    for (p, s) in &lister.out {
        println!("  param {p} {s:?}");
    }
    println!("gamma = {:?}", vec_f32(model.gamma.val()));
    println!("config json = {}", burn::config::config_to_json(&cfg));
    let scaled = model.clone().map(&mut Scale(2.0));
    println!(
        "mapper x2: head.weight[0] {} -> {}",
        vec_f32(model.head.weight.val())[0],
        vec_f32(scaled.head.weight.val())[0]
    );
    let no_extra = ModelConfig::new(3).with_extra(false).init(&device);
    println!("Option<Linear>=None num_params = {}", no_extra.num_params());
    println!("model display:\n{model}");

    // ------------------------------------------------------------ 5. seeding
    println!("\n== 5. seeding ==");
    device.seed(42);
    let m1 = cfg.init(&device);
    let w1 = vec_f32(m1.head.weight.val()); // lazy init happens here, on first access
    device.seed(42);
    let m2 = cfg.init(&device);
    let w2 = vec_f32(m2.head.weight.val());
    println!("same seed -> identical head weights: {}", w1 == w2);
    // whole-model check: materialise all params in the same order on both
    device.seed(7);
    let r1 = vec_f32(cfg.init(&device).into_record_flat());
    device.seed(7);
    let r2 = vec_f32(cfg.init(&device).into_record_flat());
    println!("same seed -> identical all params: {}", r1 == r2);
    device.seed(8);
    let r3 = vec_f32(cfg.init(&device).into_record_flat());
    println!("different seed -> different: {}", r1 != r3);
    // init is LAZY: values are drawn from the RNG at first access, so access order matters
    device.seed(42);
    let m3 = cfg.init(&device);
    let _ = vec_f32(m3.conv.weight.val()); // touch another param first
    let w3 = vec_f32(m3.head.weight.val());
    println!(
        "lazy init: same seed but different access order -> head identical: {}",
        w1 == w3
    );
    println!(
        "is_initialized before access: {}",
        cfg.init(&device).head.weight.is_initialized()
    );

    // ------------------------------------------------------------ 3. training
    println!("\n== 3. training ==");
    let ad = Device::flex().autodiff();
    ad.seed(0);
    let mut model = cfg.init(&ad);
    let mut optim = AdamWConfig::new()
        .with_weight_decay(0.01)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let loss_fn = CrossEntropyLossConfig::new().init(&ad);
    // synthetic: class = which channel has the biggest mean
    let n = 24;
    let mut xs = vec![0f32; n * 3 * 4 * 4];
    let mut ys = vec![0i64; n];
    let mut s: u32 = 12345;
    for i in 0..n {
        let cls = i % 3;
        ys[i] = cls as i64;
        for c in 0..3 {
            for k in 0..16 {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                let noise = (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
                xs[i * 48 + c * 16 + k] = noise + if c == cls { 1.0 } else { 0.0 };
            }
        }
    }
    let x_host = TensorData::new(xs, [n, 3, 4, 4]);
    let y_host = TensorData::new(ys, [n]);
    let x = Tensor::<4>::from_data(x_host.clone(), &ad);
    let y = Tensor::<1, Int>::from_data(y_host.clone(), &ad);
    let lr = 1e-2;
    let mut losses = vec![];
    for step in 0..50 {
        let logits = model.forward(x.clone());
        let loss = loss_fn.forward(logits, y.clone());
        let l = loss.clone().into_scalar::<f32>();
        losses.push(l);
        let grads = loss.backward();
        let grads = GradientsParams::from_grads(grads, &model);
        model = optim.step(lr, model, grads);
        if step % 10 == 0 || step == 49 {
            println!("  step {step:2} loss {l:.4}");
        }
    }
    println!(
        "loss decreased: {} ({:.4} -> {:.4})",
        losses[49] < losses[0],
        losses[0],
        losses[49]
    );
    println!(
        "gamma after training = {:?} (is_autodiff {})",
        vec_f32(model.gamma.val()),
        model.gamma.val().is_autodiff()
    );

    // ------------------------------------------------------------ 4. inference
    println!("\n== 4. inference ==");
    let infer = model.valid(); // strips autodiff, disables Dropout's training flag
    println!(
        "valid(): gamma.is_autodiff = {}, dropout.training enabled = {}",
        infer.gamma.val().is_autodiff(),
        infer.dropout.training.is_enabled()
    );
    let x_plain = Tensor::<4>::from_data(x_host.clone(), &device);
    let o1 = vec_f32(infer.forward(x_plain.clone()));
    let o2 = vec_f32(infer.forward(x_plain.clone()));
    println!("valid model deterministic (dropout off): {}", o1 == o2);
    // the training model on an AD input applies dropout -> outputs differ
    let t1 = vec_f32(model.forward(x.clone()));
    let t2 = vec_f32(model.forward(x.clone()));
    println!(
        "train model on AD input: dropout active (outputs differ) = {}",
        t1 != t2
    );
    // alternative: to_device(without_autodiff) (dropout flag stays on, but Dropout also skips when input is not AD)
    let moved = model.clone().to_device(&ad.clone().without_autodiff());
    let o3 = vec_f32(moved.forward(x_plain.clone()));
    println!(
        "to_device(without_autodiff): is_autodiff = {}, max|diff vs valid| = {}",
        moved.head.weight.val().is_autodiff(),
        max_abs_diff(&o1, &o3)
    );
    let vm = moved.valid();
    println!(
        "  ...then .valid(): is_autodiff = {}, max|diff vs valid| = {}",
        vm.head.weight.val().is_autodiff(),
        max_abs_diff(&o1, &vec_f32(vm.forward(x_plain.clone())))
    );
    println!("Device::default() = {:?}", Device::default());
    let acc = infer
        .forward(x_plain.clone())
        .argmax(1)
        .squeeze_dim::<1>(1)
        .equal(Tensor::<1, Int>::from_data(y_host.clone(), &device))
        .int()
        .sum()
        .into_scalar::<i64>();
    println!("train accuracy = {acc}/{n}");

    // ------------------------------------------------------------ 6. save / load + resume
    println!("\n== 6. save/load ==");
    let dir = std::env::temp_dir().join("burn_probe");
    std::fs::create_dir_all(&dir).unwrap();
    let mpath = dir.join("model.bpk");
    let opath = dir.join("optim.bpk");
    model.clone().save_file(&mpath).unwrap(); // == model.into_record().save(path)
    optim.save(&opath).unwrap(); // == optim.to_record().save(path)
    println!(
        "saved {} ({} B) and {} ({} B)",
        mpath.display(),
        std::fs::metadata(&mpath).unwrap().len(),
        opath.display(),
        std::fs::metadata(&opath).unwrap().len()
    );

    // load into a fresh plain-device model for inference
    let loaded = cfg.init(&device).load_file(&mpath).valid();
    let o4 = vec_f32(loaded.forward(x_plain.clone()));
    println!(
        "reloaded model identical outputs: {} (max diff {})",
        o1 == o4,
        max_abs_diff(&o1, &o4)
    );

    // resume training exactly: continue original vs reload model + optimizer
    let mut optim_b = AdamWConfig::new()
        .with_weight_decay(0.01)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init()
        .load(&opath)
        .unwrap();
    let mut model_b = cfg
        .init(&ad)
        .load_record(ModuleRecord::load(&mpath).unwrap());
    println!(
        "param ids restored by load: {}",
        model_b.head.weight.id == model.head.weight.id
    );
    let mut model_a = model;
    for _ in 0..3 {
        // dropout consumes RNG: seed both runs identically
        ad.seed(99);
        let ga = GradientsParams::from_grads(
            loss_fn
                .forward(model_a.forward(x.clone()), y.clone())
                .backward(),
            &model_a,
        );
        model_a = optim.step(lr, model_a, ga);
    }
    for _ in 0..3 {
        ad.seed(99);
        let gb = GradientsParams::from_grads(
            loss_fn
                .forward(model_b.forward(x.clone()), y.clone())
                .backward(),
            &model_b,
        );
        model_b = optim_b.step(lr, model_b, gb);
    }
    let wa = vec_f32(model_a.head.weight.val());
    let wb = vec_f32(model_b.head.weight.val());
    println!(
        "resume: 3 more steps, original vs reloaded max diff = {}",
        max_abs_diff(&wa, &wb)
    );
    // a fresh optimizer (no state) diverges, showing the state mattered
    let mut optim_c = AdamWConfig::new()
        .with_weight_decay(0.01)
        .with_grad_clipping(Some(GradientClippingConfig::Norm(1.0)))
        .init();
    let mut model_c = cfg.init(&ad).load_file(&mpath);
    for _ in 0..3 {
        ad.seed(99);
        let gc = GradientsParams::from_grads(
            loss_fn
                .forward(model_c.forward(x.clone()), y.clone())
                .backward(),
            &model_c,
        );
        model_c = optim_c.step(lr, model_c, gc);
    }
    println!(
        "fresh optimizer instead: max diff = {}",
        max_abs_diff(&wa, &vec_f32(model_c.head.weight.val()))
    );
    // in-memory bytes
    let bytes = model_a.clone().into_record().into_bytes().unwrap();
    let rec = ModuleRecord::from_bytes(bytes).unwrap();
    println!("in-memory record: {} tensors", rec.len());

    // ------------------------------------------------------------ 8. partial loading
    println!("\n== 8. partial loading ==");
    // target: 5 classes (head shape differs), depth 3 (extra block absent from record), no `extra`
    let cfg2 = ModelConfig::new(5).with_depth(3).with_extra(false);
    let target = cfg2.init(&device);
    let head_before = vec_f32(target.head.weight.val());
    let strict = cfg2
        .init(&device)
        .try_load_record(ModuleRecord::load(&mpath).unwrap());
    println!(
        "strict load error: {}",
        strict
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default()
            .chars()
            .take(300)
            .collect::<String>()
    );
    let rec = ModuleRecord::load(&mpath)
        .unwrap()
        .validate(false) // shape mismatch -> skip (keep init) instead of error
        .allow_partial(true) // params missing from record keep their init
        .allow_unused(true); // record entries with no matching param are ignored
    let ft = target.try_load_record(rec).unwrap();
    let conv_same =
        vec_f32(ft.conv.weight.val()) == vec_f32(model_a.clone().valid().conv.weight.val());
    let blk0_same = vec_f32(ft.blocks[0].fc.weight.val())
        == vec_f32(model_a.clone().valid().blocks[0].fc.weight.val());
    println!("  conv loaded = {conv_same} (model_a moved 3 steps after save -> expect false)");
    let saved = cfg.init(&device).load_file(&mpath);
    println!(
        "  conv loaded from file = {}",
        vec_f32(ft.conv.weight.val()) == vec_f32(saved.conv.weight.val())
    );
    println!(
        "  blocks.0 loaded from file = {}",
        vec_f32(ft.blocks[0].fc.weight.val()) == vec_f32(saved.blocks[0].fc.weight.val())
    );
    let _ = blk0_same;
    println!(
        "  head (shape differs) kept init = {}",
        vec_f32(ft.head.weight.val()) == head_before
    );
    println!("  head dims = {:?}", ft.head.weight.val().dims());
    // group-restricted record: save/load only some params
    let grp = burn::module::ParamGroup::from_predicate("blocks");
    let rec_g = saved.clone().into_record_group(grp);
    println!(
        "  into_record_group(from_predicate(\"blocks\")): {} tensors",
        rec_g.len()
    );
    let _ = ft;
    // require_grad only means something on an autodiff device
    let frozen = cfg
        .init(&ad)
        .freeze_group(burn::module::ParamGroup::from_predicate("conv"));
    println!(
        "  freeze_group(conv): conv.weight require_grad={}, head require_grad={}",
        frozen.conv.weight.val().is_require_grad(),
        frozen.head.weight.val().is_require_grad()
    );
    let _ = ParamId::new();

    // ------------------------------------------------------------ 9. timing
    println!("\n== 9. timing ==");
    let d = 128;
    let seq = 64;
    let blk = TBlock::new(d, 4, &device);
    for batch in [1usize, 8] {
        let xin = Tensor::<3>::random([batch, seq, d], Distribution::Default, &device);
        for _ in 0..3 {
            let _ = vec_f32(blk.forward(xin.clone()));
        }
        let mut ts = vec![];
        for _ in 0..21 {
            let t0 = Instant::now();
            let out = blk.forward(xin.clone());
            let _ = out.into_data(); // force execution
            ts.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
        println!(
            "TBlock d={d} seq={seq} heads=4 batch={batch}: median {:.3} ms",
            ts[ts.len() / 2]
        );
    }
    let big = Tensor::<2>::random([512, 512], Distribution::Default, &device);
    let t0 = Instant::now();
    for _ in 0..10 {
        let _ = big.clone().matmul(big.clone()).into_data();
    }
    let dt = t0.elapsed().as_secs_f64() / 10.0;
    println!(
        "512x512 matmul: {:.3} ms ({:.1} GFLOP/s)",
        dt * 1e3,
        2.0 * 512f64.powi(3) / dt / 1e9
    );
    println!("\nDONE");
}

trait FlatRecord {
    fn into_record_flat(self) -> Tensor<1>;
}
impl FlatRecord for Model {
    /// All float params flattened and concatenated (visit order).
    fn into_record_flat(self) -> Tensor<1> {
        struct Flat(Vec<Tensor<1>>);
        impl ModuleVisitor for Flat {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0.push(p.val().flatten(0, D - 1));
            }
        }
        let mut f = Flat(vec![]);
        self.visit(&mut f);
        Tensor::cat(f.0, 0)
    }
}

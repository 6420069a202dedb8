//! DINOv2 with registers (`Dinov2WithRegistersModel`), as transformers computes it.
//!
//! Patch embedding, CLS token, position embeddings (resized from the trained
//! grid with PyTorch's antialiased bicubic when the input grid differs),
//! register tokens inserted after CLS, pre-norm blocks with layer scale and an
//! MLP or SwiGLU feed-forward, final LayerNorm.

use std::collections::HashMap;
use std::sync::Mutex;

use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{Checkpoint, ShapeList, Weights, to_device};
use crate::error::{Error, Result};
use crate::nn::attention::{Operand, multi_head};
use crate::nn::interpolate::{Filter, resize};
use crate::nn::{Activation, LayerNorm, Linear};

/// An int or an `[h, w]` pair, as `image_size` / `patch_size` may be written.
#[derive(Debug, Clone, Copy, Deserialize, Serialize)]
#[serde(untagged)]
pub enum Size2 {
    /// Square.
    Square(usize),
    /// `[height, width]`.
    Pair([usize; 2]),
}

impl Size2 {
    /// `(height, width)`.
    pub fn hw(self) -> (usize, usize) {
        match self {
            Size2::Square(s) => (s, s),
            Size2::Pair([h, w]) => (h, w),
        }
    }
}

/// `Dinov2WithRegistersConfig`: the `config.json` fields this model reads, with transformers' defaults.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct Dinov2Config {
    /// Must be `dinov2_with_registers`.
    pub model_type: String,
    /// Token width.
    pub hidden_size: usize,
    /// Number of blocks.
    pub num_hidden_layers: usize,
    /// Attention heads per block.
    pub num_attention_heads: usize,
    /// MLP hidden width = `int(hidden_size * mlp_ratio)`.
    pub mlp_ratio: f64,
    /// MLP activation (SwiGLU always uses SiLU).
    pub hidden_act: String,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
    /// Training resolution: fixes the position-embedding grid.
    pub image_size: Size2,
    /// Patch size.
    pub patch_size: Size2,
    /// Input channels.
    pub num_channels: usize,
    /// Whether q/k/v have biases.
    pub qkv_bias: bool,
    /// SwiGLU instead of the GELU MLP.
    pub use_swiglu_ffn: bool,
    /// Register tokens after CLS.
    pub num_register_tokens: usize,
}

impl Default for Dinov2Config {
    fn default() -> Self {
        Dinov2Config {
            model_type: "dinov2_with_registers".into(),
            hidden_size: 768,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            mlp_ratio: 4.0,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
            image_size: Size2::Square(224),
            patch_size: Size2::Square(16),
            num_channels: 3,
            qkv_bias: true,
            use_swiglu_ffn: false,
            num_register_tokens: 4,
        }
    }
}

impl Dinov2Config {
    /// `facebook/dinov2-with-registers-large`: ViT-L/14 with 4 registers, trained at 518.
    pub fn vit_large_reg4() -> Self {
        Dinov2Config {
            model_type: "dinov2_with_registers".into(),
            hidden_size: 1024,
            num_hidden_layers: 24,
            num_attention_heads: 16,
            mlp_ratio: 4.0,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
            image_size: Size2::Square(518),
            patch_size: Size2::Square(14),
            num_channels: 3,
            qkv_bias: true,
            use_swiglu_ffn: false,
            num_register_tokens: 4,
        }
    }

    /// Width of the feed-forward hidden layer (SwiGLU keeps 2/3, rounded up to a multiple of 8).
    pub fn ffn_hidden(&self) -> usize {
        let hidden = (self.hidden_size as f64 * self.mlp_ratio) as usize;
        if self.use_swiglu_ffn { ((hidden as f64 * 2.0 / 3.0) as usize).div_ceil(8) * 8 } else { hidden }
    }

    /// The trained patch grid `(rows, cols)`.
    pub fn trained_grid(&self) -> (usize, usize) {
        let (ih, iw) = self.image_size.hw();
        let (ph, pw) = self.patch_size.hw();
        (ih / ph, iw / pw)
    }

    /// Checks the values this implementation depends on; `path` names the config in errors.
    pub fn validate(&self, path: &std::path::Path) -> Result<()> {
        if self.model_type != "dinov2_with_registers" {
            return Err(Error::config(path, "model_type", format!("expected \"dinov2_with_registers\", found {:?}", self.model_type)));
        }
        if self.hidden_size == 0 || self.num_attention_heads == 0 || !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return Err(Error::config(
                path,
                "num_attention_heads",
                format!("hidden_size {} must be a positive multiple of num_attention_heads {}", self.hidden_size, self.num_attention_heads),
            ));
        }
        let (ph, pw) = self.patch_size.hw();
        if ph == 0 || pw == 0 {
            return Err(Error::config(path, "patch_size", "must be positive"));
        }
        if !self.use_swiglu_ffn && Activation::from_name(&self.hidden_act).is_none() {
            return Err(Error::config(path, "hidden_act", format!("unsupported activation {:?}", self.hidden_act)));
        }
        Ok(())
    }
}

/// Tensor names inside one block: (name `save_pretrained` writes, as on the hub;
/// the name transformers >= 5 uses in memory). Either is accepted.
const LAYER_KEYS: &[(&str, &str)] = &[
    ("attention.attention.query", "attention.q_proj"),
    ("attention.attention.key", "attention.k_proj"),
    ("attention.attention.value", "attention.v_proj"),
    ("attention.output.dense", "attention.o_proj"),
    ("mlp.weights_out", "mlp.down_proj"),
];

/// The name of `name` (hub spelling) inside the block `w` is in, as this file spells it.
fn layer_key(w: &Weights, name: &'static str) -> &'static str {
    if w.pp(name).contains("weight") {
        return name;
    }
    match LAYER_KEYS.iter().find(|(h, _)| *h == name) {
        Some(&(_, new)) if w.pp(new).contains("weight") => new,
        _ => name,
    }
}

/// Feed-forward of a block.
#[derive(Debug)]
enum Ffn {
    Mlp { fc1: Linear, fc2: Linear, act: Activation },
    /// `weights_in` holds gate and up projections side by side (gate first).
    SwiGlu { weights_in: Linear, weights_out: Linear, hidden: usize },
}

impl Ffn {
    /// `residual + layer_scale2 * ffn(x)` (the scale lives in the output layer).
    fn forward_add(&self, x: Tensor<3>, residual: Tensor<3>) -> Tensor<3> {
        match self {
            Ffn::Mlp { fc1, fc2, act } => fc2.forward_add(fc1.forward_act(x, *act), residual),
            Ffn::SwiGlu { weights_in, weights_out, hidden } => {
                let h = weights_in.forward(x);
                let gate = h.clone().narrow(2, 0, *hidden);
                let up = h.narrow(2, *hidden, *hidden);
                weights_out.forward_add(Activation::Silu.forward(gate) * up, residual)
            }
        }
    }

    fn with_scale(self, scale: Vec<f32>, device: &Device) -> Self {
        match self {
            Ffn::Mlp { fc1, fc2, act } => Ffn::Mlp { fc1, fc2: fc2.with_scale(scale, device), act },
            Ffn::SwiGlu { weights_in, weights_out, hidden } => Ffn::SwiGlu { weights_in, weights_out: weights_out.with_scale(scale, device), hidden },
        }
    }
}

/// One pre-norm transformer block.
#[derive(Debug)]
struct Block {
    norm1: LayerNorm,
    /// q, k and v projections fused into one `[D, 3D]` matmul.
    qkv: Linear,
    /// The output projection, with `layer_scale1` as its output scale.
    proj: Linear,
    norm2: LayerNorm,
    /// The feed-forward, with `layer_scale2` on its output layer.
    ffn: Ffn,
    heads: usize,
}

impl Block {
    /// Loads the block of the scope `w` is in (`encoder.layer.I`).
    fn load(w: &Weights, cfg: &Dinov2Config) -> Result<Self> {
        let d = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let q = layer_key(w, "attention.attention.query");
        let k = layer_key(w, "attention.attention.key");
        let v = layer_key(w, "attention.attention.value");
        let o = layer_key(w, "attention.output.dense");
        let hidden = cfg.ffn_hidden();
        let ffn = if cfg.use_swiglu_ffn {
            let mlp = w.pp("mlp");
            let weights_in = if mlp.contains("weights_in.weight") {
                Linear::load(&mlp.pp("weights_in"), d, 2 * hidden, true)?
            } else {
                Linear::load_fused(&mlp, &["gate_proj", "up_proj"], d, hidden, true)?
            };
            let out = layer_key(w, "mlp.weights_out");
            Ffn::SwiGlu { weights_in, weights_out: Linear::load(&w.pp(out), hidden, d, true)?, hidden }
        } else {
            Ffn::Mlp {
                fc1: Linear::load(&w.pp("mlp.fc1"), d, hidden, true)?,
                fc2: Linear::load(&w.pp("mlp.fc2"), hidden, d, true)?,
                act: Activation::from_name(&cfg.hidden_act).expect("validated"),
            }
        };
        let device = w.device().clone();
        let ls1 = w.host("layer_scale1.lambda1", &[d])?;
        let ls2 = w.host("layer_scale2.lambda1", &[d])?;
        Ok(Block {
            norm1: LayerNorm::load(&w.pp("norm1"), d, eps)?,
            qkv: Linear::load_fused(w, &[q, k, v], d, d, cfg.qkv_bias)?,
            proj: Linear::load(&w.pp(o), d, d, true)?.with_scale(ls1, &device),
            norm2: LayerNorm::load(&w.pp("norm2"), d, eps)?,
            ffn: ffn.with_scale(ls2, &device),
            heads: cfg.num_attention_heads,
        })
    }

    /// `x + ls1 * attn(norm1(x))`, then `x + ls2 * ffn(norm2(x))`.
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let d = x.dims()[2];
        let qkv = self.qkv.forward(self.norm1.forward(x.clone()));
        let a = multi_head(Operand::at(&qkv, 0), Operand::at(&qkv, d), Operand::at(&qkv, 2 * d), self.heads, d / self.heads, None);
        let x = self.proj.forward_add(a, x);
        self.ffn.forward_add(self.norm2.forward(x.clone()), x)
    }
}

/// Outputs of [`Dinov2Model::forward`].
#[derive(Debug, Clone)]
pub struct Dinov2Output {
    /// `[B, 1 + R + N, D]`: CLS, registers, patch tokens, after the final LayerNorm.
    pub last_hidden_state: Tensor<3>,
    /// `[B, D]`: the CLS token of `last_hidden_state`.
    pub pooler_output: Tensor<2>,
}

/// `Dinov2WithRegistersModel` in eval mode.
#[derive(Debug)]
pub struct Dinov2Model {
    /// The config it was built from.
    pub config: Dinov2Config,
    /// Patch projection as a linear map over flattened `(c, ky, kx)` patches.
    patch_embed: Linear,
    cls_token: Tensor<3>,
    register_tokens: Option<Tensor<3>>,
    /// `[1 + N, D]` on the host, for resizing.
    pos_host: Vec<f32>,
    /// Position embeddings per patch grid, resized once and kept.
    pos_cache: Mutex<HashMap<(usize, usize), Tensor<3>>>,
    blocks: Vec<Block>,
    layernorm: LayerNorm,
    device: Device,
}

impl Dinov2Model {
    /// Loads a checkpoint directory (`config.json` + `model.safetensors`).
    pub fn from_checkpoint(dir: impl AsRef<std::path::Path>, device: &Device) -> Result<Self> {
        let ckpt = Checkpoint::open(dir)?;
        let config = ckpt.validated_config(Dinov2Config::validate)?;
        ckpt.weights(device)?.build(|w| Self::load(w, config))
    }

    /// Loads from weights with hub key names; the caller checks that every tensor was used ([`Weights::build`] does).
    pub fn load(w: &Weights, config: Dinov2Config) -> Result<Self> {
        let d = config.hidden_size;
        let c = config.num_channels;
        let (ph, pw) = config.patch_size.hw();
        let (gh, gw) = config.trained_grid();
        let device = w.device().clone();
        let conv = w.host("embeddings.patch_embeddings.projection.weight", &[d, c, ph, pw])?;
        let conv_b = w.host("embeddings.patch_embeddings.projection.bias", &[d])?;
        let patch_embed = Linear::from_pytorch(conv, Some(conv_b), c * ph * pw, d, &device);
        let cls_token = w.tensor("embeddings.cls_token", [1, 1, d])?;
        // Only used for masked-image pre-training, which inference never does.
        if w.contains("embeddings.mask_token") {
            w.host("embeddings.mask_token", &[1, d])?;
        }
        let r = config.num_register_tokens;
        let register_tokens = if r > 0 {
            Some(w.tensor("embeddings.register_tokens", [1, r, d])?)
        } else {
            // transformers keeps an empty `[1, 0, D]` parameter when there are no registers.
            if w.contains("embeddings.register_tokens") {
                w.host("embeddings.register_tokens", &[1, 0, d])?;
            }
            None
        };
        let pos_host = w.host("embeddings.position_embeddings", &[1, 1 + gh * gw, d])?;
        let blocks = (0..config.num_hidden_layers)
            .map(|i| Block::load(&w.pp("encoder.layer").pp(i), &config))
            .collect::<Result<Vec<_>>>()?;
        let layernorm = LayerNorm::load(&w.pp("layernorm"), d, config.layer_norm_eps)?;
        Ok(Dinov2Model {
            config,
            patch_embed,
            cls_token,
            register_tokens,
            pos_host,
            pos_cache: Mutex::new(HashMap::new()),
            blocks,
            layernorm,
            device,
        })
    }

    /// A model with seeded random weights (shape tests and benchmarks; never for results).
    pub fn random(config: Dinov2Config, seed: u64, device: &Device) -> Result<Self> {
        Weights::new(random_checkpoint(&config, seed), device).build(|w| Self::load(w, config))
    }

    /// The device it runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Number of tokens before the patch tokens (CLS + registers).
    pub fn prefix_tokens(&self) -> usize {
        1 + self.config.num_register_tokens
    }

    /// Position embeddings `[1, 1 + gh*gw, D]` for a `gh x gw` patch grid, as
    /// `interpolate_pos_encoding` makes them: unchanged when the grid has as
    /// many patches as the trained one and the input is square, else the patch
    /// part resized with antialiased bicubic (in f32) from the square trained grid.
    fn position_embeddings(&self, gh: usize, gw: usize, square_input: bool) -> Result<Tensor<3>> {
        let d = self.config.hidden_size;
        let n_pos = self.pos_host.len() / d - 1;
        let key = if n_pos == gh * gw && square_input { (0, 0) } else { (gh, gw) };
        if let Some(t) = self.pos_cache.lock().expect("pos cache poisoned").get(&key) {
            return Ok(t.clone());
        }
        let data = if key == (0, 0) {
            self.pos_host.clone()
        } else {
            let side = (n_pos as f64).sqrt().round() as usize;
            if side * side != n_pos {
                return Err(Error::Input(format!(
                    "dinov2: cannot resize a non-square grid of {n_pos} position embeddings to {gh}x{gw} patches"
                )));
            }
            // [N, D] -> [D, side, side], resize, -> [gh*gw, D].
            let patch = &self.pos_host[d..];
            let mut chw = vec![0.0f32; d * n_pos];
            for p in 0..n_pos {
                for c in 0..d {
                    chw[c * n_pos + p] = patch[p * d + c];
                }
            }
            let resized = resize(&chw, d, (side, side), (gh, gw), Filter::BicubicAntialias);
            let mut out = Vec::with_capacity((1 + gh * gw) * d);
            out.extend_from_slice(&self.pos_host[..d]);
            for p in 0..gh * gw {
                out.extend((0..d).map(|c| resized[c * gh * gw + p]));
            }
            out
        };
        let n = data.len() / d;
        let t = to_device(data, [1, n, d], &self.device);
        self.pos_cache.lock().expect("pos cache poisoned").insert(key, t.clone());
        Ok(t)
    }

    /// Checks a `[B, C, H, W]` input shape against the config; returns the patch grid.
    pub fn check_input(&self, dims: &[usize]) -> std::result::Result<(usize, usize), String> {
        let (ph, pw) = self.config.patch_size.hw();
        let c = self.config.num_channels;
        match *dims {
            [b, ch, h, w] if b > 0 && ch == c && h > 0 && w > 0 && h % ph == 0 && w % pw == 0 => Ok((h / ph, w / pw)),
            _ => Err(format!("[B>=1, {c}, H, W] with H a positive multiple of {ph} and W of {pw}")),
        }
    }

    /// Forward pass on `pixel_values` `[B, C, H, W]` (H, W multiples of the patch size).
    pub fn forward(&self, pixel_values: Tensor<4>) -> Result<Dinov2Output> {
        let dims = pixel_values.dims();
        let (gh, gw) = self.check_input(&dims).map_err(|e| Error::Input(format!("dinov2: pixel_values {dims:?}, expected {e}")))?;
        let [b, c, h, w] = dims;
        let (ph, pw) = self.config.patch_size.hw();
        let d = self.config.hidden_size;
        let patches = pixel_values
            .reshape([b, c, gh, ph, gw, pw])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b, gh * gw, c * ph * pw]);
        let patches = self.patch_embed.forward(patches);
        let cls = self.cls_token.clone().expand([b, 1, d]);
        let x = Tensor::cat(vec![cls, patches], 1) + self.position_embeddings(gh, gw, h == w)?;
        let x = match &self.register_tokens {
            Some(r) => {
                let n = x.dims()[1];
                let reg = r.clone().expand([b, self.config.num_register_tokens, d]);
                Tensor::cat(vec![x.clone().narrow(1, 0, 1), reg, x.narrow(1, 1, n - 1)], 1)
            }
            None => x,
        };
        let x = self.blocks.iter().fold(x, |x, blk| blk.forward(x));
        let last_hidden_state = self.layernorm.forward(x);
        let pooler_output = last_hidden_state.clone().narrow(1, 0, 1).reshape([b, d]);
        Ok(Dinov2Output { last_hidden_state, pooler_output })
    }

    /// Patch tokens of the final LayerNorm as a feature map `[B, D, H/p, W/p]` (what the pipeline uses).
    pub fn patch_features(&self, pixel_values: Tensor<4>) -> Result<Tensor<4>> {
        let [b, _, h, w] = pixel_values.dims();
        let (ph, pw) = self.config.patch_size.hw();
        let out = self.forward(pixel_values)?.last_hidden_state;
        let [_, n, d] = out.dims();
        let p = self.prefix_tokens();
        Ok(out.narrow(1, p, n - p).reshape([b, h / ph, w / pw, d]).permute([0, 3, 1, 2]))
    }
}

/// A checkpoint of seeded random weights with the hub's names and shapes.
pub fn random_checkpoint(cfg: &Dinov2Config, seed: u64) -> crate::checkpoint::TensorFile {
    let d = cfg.hidden_size;
    let (ph, pw) = cfg.patch_size.hw();
    let (gh, gw) = cfg.trained_grid();
    let h = cfg.ffn_hidden();
    let s = ShapeList::default();
    s.add("embeddings.patch_embeddings.projection.weight", [d, cfg.num_channels, ph, pw]);
    s.add("embeddings.patch_embeddings.projection.bias", [d]);
    s.add("embeddings.cls_token", [1, 1, d]);
    s.add("embeddings.mask_token", [1, d]);
    s.add("embeddings.position_embeddings", [1, 1 + gh * gw, d]);
    s.norm("layernorm", d);
    if cfg.num_register_tokens > 0 {
        s.add("embeddings.register_tokens", [1, cfg.num_register_tokens, d]);
    }
    for i in 0..cfg.num_hidden_layers {
        let p = s.pp("encoder.layer").pp(i);
        for n in ["attention.attention.query", "attention.attention.key", "attention.attention.value", "attention.output.dense"] {
            p.linear(n, d, d);
        }
        for n in ["norm1", "norm2"] {
            p.norm(n, d);
        }
        p.add("layer_scale1.lambda1", [d]);
        p.add("layer_scale2.lambda1", [d]);
        let (a, b, wi) = if cfg.use_swiglu_ffn { ("weights_in", "weights_out", 2 * h) } else { ("fc1", "fc2", h) };
        let mlp = p.pp("mlp");
        mlp.linear(a, d, wi);
        mlp.linear(b, h, d);
    }
    crate::checkpoint::random_file(&s.into_vec(), seed, 0.02)
}

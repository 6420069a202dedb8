//! `Sam2Config` and its sub-configs, field names and defaults as transformers 5.27.1 writes them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::nn::Activation;

/// An int or an `[a, b]` pair (transformers accepts both for sizes, strides, kernels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum IntOrPair {
    /// The same value for both axes.
    Int(usize),
    /// `[height, width]`.
    Pair([usize; 2]),
}

impl IntOrPair {
    /// `(height, width)`.
    pub fn hw(self) -> (usize, usize) {
        match self {
            IntOrPair::Int(v) => (v, v),
            IntOrPair::Pair([h, w]) => (h, w),
        }
    }
}

fn pair(v: usize) -> IntOrPair {
    IntOrPair::Pair([v, v])
}

/// `Sam2HieraDetConfig`: the Hiera trunk.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct HieraConfig {
    /// Patch-embedding width (= `embed_dim_per_stage[0]`).
    pub hidden_size: usize,
    /// Input channels.
    pub num_channels: usize,
    /// Training resolution (informational; the trunk runs at any size its windows allow).
    pub image_size: IntOrPair,
    /// Patch-embedding convolution kernel.
    pub patch_kernel_size: IntOrPair,
    /// Patch-embedding convolution stride.
    pub patch_stride: IntOrPair,
    /// Patch-embedding convolution padding.
    pub patch_padding: IntOrPair,
    /// Max-pool kernel and stride of the query pooling between stages.
    pub query_stride: IntOrPair,
    /// Grid of the background position embedding, resized (bicubic) to the feature map.
    pub window_positional_embedding_background_size: [usize; 2],
    /// Stages `1..=num_query_pool_stages` pool their queries in their first block.
    pub num_query_pool_stages: usize,
    /// Blocks in each stage.
    pub blocks_per_stage: Vec<usize>,
    /// Width of each stage.
    pub embed_dim_per_stage: Vec<usize>,
    /// Attention heads of each stage.
    pub num_attention_heads_per_stage: Vec<usize>,
    /// Attention window of each stage (the first block of a stage uses the previous stage's).
    pub window_size_per_stage: Vec<usize>,
    /// Indices (over all blocks) of the blocks with global attention.
    pub global_attention_blocks: Vec<usize>,
    /// MLP hidden width = `int(dim * mlp_ratio)`.
    pub mlp_ratio: f64,
    /// MLP activation.
    pub hidden_act: String,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f64,
}

impl Default for HieraConfig {
    fn default() -> Self {
        HieraConfig {
            hidden_size: 96,
            num_channels: 3,
            image_size: pair(1024),
            patch_kernel_size: pair(7),
            patch_stride: pair(4),
            patch_padding: pair(3),
            query_stride: pair(2),
            window_positional_embedding_background_size: [7, 7],
            num_query_pool_stages: 3,
            blocks_per_stage: vec![1, 2, 7, 2],
            embed_dim_per_stage: vec![96, 192, 384, 768],
            num_attention_heads_per_stage: vec![1, 2, 4, 8],
            window_size_per_stage: vec![8, 4, 14, 7],
            global_attention_blocks: vec![5, 7, 9],
            mlp_ratio: 4.0,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
        }
    }
}

/// `Sam2VisionConfig`: trunk + FPN neck.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct VisionConfig {
    /// The Hiera trunk.
    pub backbone_config: HieraConfig,
    /// Channels of the trunk's stages, lowest resolution first (one neck conv each).
    pub backbone_channel_list: Vec<usize>,
    /// Sizes of the FPN levels the model uses, highest resolution first.
    pub backbone_feature_sizes: Vec<[usize; 2]>,
    /// FPN width.
    pub fpn_hidden_size: usize,
    /// Neck convolution kernel.
    pub fpn_kernel_size: usize,
    /// Neck convolution stride.
    pub fpn_stride: usize,
    /// Neck convolution padding.
    pub fpn_padding: usize,
    /// Levels that add the 2x-upsampled level below them.
    pub fpn_top_down_levels: Vec<usize>,
    /// How many FPN levels (from the highest resolution) the model uses.
    pub num_feature_levels: usize,
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            backbone_config: HieraConfig::default(),
            backbone_channel_list: vec![768, 384, 192, 96],
            backbone_feature_sizes: vec![[256, 256], [128, 128], [64, 64]],
            fpn_hidden_size: 256,
            fpn_kernel_size: 1,
            fpn_stride: 1,
            fpn_padding: 0,
            fpn_top_down_levels: vec![2, 3],
            num_feature_levels: 3,
        }
    }
}

/// `Sam2PromptEncoderConfig`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct PromptEncoderConfig {
    /// Embedding width.
    pub hidden_size: usize,
    /// Model input size: prompt coordinates are normalised by it.
    pub image_size: IntOrPair,
    /// `image_size / patch_size` is the image-embedding grid.
    pub patch_size: IntOrPair,
    /// Channels of the (unused here) mask-prompt embedding.
    pub mask_input_channels: usize,
    /// Rows of `point_embed` (box corners use rows 2 and 3).
    pub num_point_embeddings: usize,
    /// Activation of the mask-prompt embedding.
    pub hidden_act: String,
    /// LayerNorm epsilon of the mask-prompt embedding.
    pub layer_norm_eps: f64,
    /// Std of the random-Fourier matrix at initialisation (no effect on a loaded model).
    pub scale: f64,
}

impl Default for PromptEncoderConfig {
    fn default() -> Self {
        PromptEncoderConfig {
            hidden_size: 256,
            image_size: IntOrPair::Int(1024),
            patch_size: IntOrPair::Int(16),
            mask_input_channels: 16,
            num_point_embeddings: 4,
            hidden_act: "gelu".into(),
            layer_norm_eps: 1e-6,
            scale: 1.0,
        }
    }
}

/// `Sam2MaskDecoderConfig`.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct MaskDecoderConfig {
    /// Token width (= the FPN width).
    pub hidden_size: usize,
    /// Activation name (the decoder hard-codes GELU and ReLU; kept for the record).
    pub hidden_act: String,
    /// Hidden width of the two-way blocks' MLPs.
    pub mlp_dim: usize,
    /// Two-way blocks; also, as in transformers, the number of layers of their MLPs.
    pub num_hidden_layers: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Cross-attention inner width = `hidden_size / attention_downsample_rate`.
    pub attention_downsample_rate: usize,
    /// Mask tokens beyond the single-mask one.
    pub num_multimask_outputs: usize,
    /// Layers of the IoU head.
    pub iou_head_depth: usize,
    /// Hidden width of the IoU head.
    pub iou_head_hidden_dim: usize,
    /// Single-mask output falls back to the best multimask output when unstable.
    pub dynamic_multimask_via_stability: bool,
    /// Logit offset of the stability score.
    pub dynamic_multimask_stability_delta: f64,
    /// Stability below which the fallback happens.
    pub dynamic_multimask_stability_thresh: f64,
}

impl Default for MaskDecoderConfig {
    fn default() -> Self {
        MaskDecoderConfig {
            hidden_size: 256,
            hidden_act: "gelu".into(),
            mlp_dim: 2048,
            num_hidden_layers: 2,
            num_attention_heads: 8,
            attention_downsample_rate: 2,
            num_multimask_outputs: 3,
            iou_head_depth: 3,
            iou_head_hidden_dim: 256,
            dynamic_multimask_via_stability: true,
            dynamic_multimask_stability_delta: 0.05,
            dynamic_multimask_stability_thresh: 0.98,
        }
    }
}

/// `Sam2Config` / `Sam2VideoConfig`: the `config.json` of a SAM2.1 checkpoint.
/// The hub's `facebook/sam2.1-*` checkpoints are video models (`sam2_video`);
/// their image side is `Sam2Model`'s, so either type loads as an image model.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct Sam2Config {
    /// `sam2` or `sam2_video`.
    pub model_type: String,
    /// Trunk and neck.
    pub vision_config: VisionConfig,
    /// Prompt encoder.
    pub prompt_encoder_config: PromptEncoderConfig,
    /// Mask decoder.
    pub mask_decoder_config: MaskDecoderConfig,
    /// The video model's fields (top-level keys of a `sam2_video` config).
    #[serde(flatten)]
    pub video: VideoConfig,
}

/// `Sam2VideoConfig`'s own fields: the memory bank, memory encoder, memory
/// attention and object pointers (transformers 5.27.1 names and defaults).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(default)]
pub struct VideoConfig {
    /// Memory frames a tracked frame attends to: the conditioning frames plus the `num_maskmem - 1` most recent.
    pub num_maskmem: usize,
    /// Scale of the mask probabilities fed to the memory encoder.
    pub sigmoid_scale_for_mem_enc: f64,
    /// Bias of the mask probabilities fed to the memory encoder.
    pub sigmoid_bias_for_mem_enc: f64,
    /// A learned embedding marks memories of frames where the object is absent.
    pub enable_occlusion_spatial_embedding: bool,
    /// Multimask output in the SAM head at all.
    pub multimask_output_in_sam: bool,
    /// Fewest prompt points for multimask output.
    pub multimask_min_pt_num: usize,
    /// Most prompt points for multimask output.
    pub multimask_max_pt_num: usize,
    /// Multimask output on tracked (unprompted) frames.
    pub multimask_output_for_tracking: bool,
    /// Object pointers a tracked frame attends to (conditioning frames' plus recent ones).
    pub max_object_pointers_in_encoder: usize,
    /// Conditioning frames used, `-1` for all.
    pub max_cond_frame_num: i64,
    /// Sine temporal encoding (projected) on the object pointers.
    pub enable_temporal_pos_encoding_for_object_pointers: bool,
    /// Memory-attention width (= the FPN width).
    pub memory_attention_hidden_size: usize,
    /// Memory-attention layers.
    pub memory_attention_num_layers: usize,
    /// Memory-attention heads.
    pub memory_attention_num_attention_heads: usize,
    /// Inner width = `memory_attention_hidden_size / memory_attention_downsample_rate`.
    pub memory_attention_downsample_rate: usize,
    /// Hidden width of the memory-attention MLP.
    pub memory_attention_feed_forward_hidden_size: usize,
    /// Activation of the memory-attention MLP.
    pub memory_attention_feed_forward_hidden_act: String,
    /// Dropout (inactive in eval; kept for the record).
    pub memory_attention_dropout: f64,
    /// `[w, h]` of the RoPE grid: the lowest FPN level.
    pub memory_attention_rope_feat_sizes: Vec<usize>,
    /// Dropout (inactive in eval; kept for the record).
    pub memory_attention_rope_dropout: f64,
    /// `{"rope_type": "axial", "rope_theta": 10000}`.
    pub rope_parameters: Option<serde_json::Value>,
    /// Memory-encoder width (= the FPN width).
    pub memory_encoder_hidden_size: usize,
    /// Memory width `mem_dim`.
    pub memory_encoder_output_channels: usize,
    /// Mask downsampler output width (= the memory-encoder width).
    pub mask_downsampler_embed_dim: usize,
    /// Mask downsampler kernel.
    pub mask_downsampler_kernel_size: usize,
    /// Mask downsampler stride per layer.
    pub mask_downsampler_stride: usize,
    /// Mask downsampler padding.
    pub mask_downsampler_padding: usize,
    /// Mask downsampler total stride (layers = log(total) / log(stride)).
    pub mask_downsampler_total_stride: usize,
    /// Mask downsampler activation.
    pub mask_downsampler_hidden_act: String,
    /// ConvNeXt blocks of the memory fuser.
    pub memory_fuser_num_layers: usize,
    /// Memory fuser width (= the memory-encoder width).
    pub memory_fuser_embed_dim: usize,
    /// Memory fuser MLP width.
    pub memory_fuser_intermediate_dim: usize,
    /// Memory fuser depthwise kernel.
    pub memory_fuser_kernel_size: usize,
    /// Memory fuser depthwise padding.
    pub memory_fuser_padding: usize,
    /// Initial layer scale (the weights carry the trained one).
    pub memory_fuser_layer_scale_init_value: f64,
    /// Memory fuser activation.
    pub memory_fuser_hidden_act: String,
}

impl Default for VideoConfig {
    fn default() -> Self {
        VideoConfig {
            num_maskmem: 7,
            sigmoid_scale_for_mem_enc: 20.0,
            sigmoid_bias_for_mem_enc: -10.0,
            enable_occlusion_spatial_embedding: true,
            multimask_output_in_sam: true,
            multimask_min_pt_num: 0,
            multimask_max_pt_num: 1,
            multimask_output_for_tracking: true,
            max_object_pointers_in_encoder: 16,
            max_cond_frame_num: -1,
            enable_temporal_pos_encoding_for_object_pointers: true,
            memory_attention_hidden_size: 256,
            memory_attention_num_layers: 4,
            memory_attention_num_attention_heads: 1,
            memory_attention_downsample_rate: 1,
            memory_attention_feed_forward_hidden_size: 2048,
            memory_attention_feed_forward_hidden_act: "relu".into(),
            memory_attention_dropout: 0.1,
            memory_attention_rope_feat_sizes: vec![64, 64],
            memory_attention_rope_dropout: 0.1,
            rope_parameters: None,
            memory_encoder_hidden_size: 256,
            memory_encoder_output_channels: 64,
            mask_downsampler_embed_dim: 256,
            mask_downsampler_kernel_size: 3,
            mask_downsampler_stride: 2,
            mask_downsampler_padding: 1,
            mask_downsampler_total_stride: 16,
            mask_downsampler_hidden_act: "gelu".into(),
            memory_fuser_num_layers: 2,
            memory_fuser_embed_dim: 256,
            memory_fuser_intermediate_dim: 1024,
            memory_fuser_kernel_size: 7,
            memory_fuser_padding: 3,
            memory_fuser_layer_scale_init_value: 1e-6,
            memory_fuser_hidden_act: "gelu".into(),
        }
    }
}

impl VideoConfig {
    /// `rope_parameters["rope_theta"]` (10000 when absent).
    pub fn rope_theta(&self) -> f64 {
        self.rope_parameters.as_ref().and_then(|p| p.get("rope_theta")).and_then(|v| v.as_f64()).unwrap_or(10000.0)
    }

    /// Mask downsampler layers: `log2(total_stride) // log2(stride)`, as transformers computes it.
    pub fn mask_downsampler_layers(&self) -> usize {
        ((self.mask_downsampler_total_stride as f64).log2() / (self.mask_downsampler_stride as f64).log2()).floor() as usize
    }

    /// Memory-attention head width.
    pub fn memory_head_dim(&self) -> usize {
        self.memory_attention_hidden_size / self.memory_attention_downsample_rate.max(1) / self.memory_attention_num_attention_heads.max(1)
    }
}

impl Default for Sam2Config {
    fn default() -> Self {
        Sam2Config {
            model_type: "sam2".into(),
            vision_config: VisionConfig::default(),
            prompt_encoder_config: PromptEncoderConfig::default(),
            mask_decoder_config: MaskDecoderConfig::default(),
            video: VideoConfig::default(),
        }
    }
}

impl HieraConfig {
    /// Total number of blocks.
    pub fn num_blocks(&self) -> usize {
        self.blocks_per_stage.iter().sum()
    }

    /// Per block: (stage, index within the stage).
    pub fn block_positions(&self) -> Vec<(usize, usize)> {
        self.blocks_per_stage.iter().enumerate().flat_map(|(s, &n)| (0..n).map(move |b| (s, b))).collect()
    }

    /// `(dim, dim_out, heads, window_size, query_stride)` of a block, as `Sam2MultiScaleBlock` sets them.
    pub fn block_layout(&self, stage: usize, block: usize, total: usize) -> (usize, usize, usize, usize, Option<(usize, usize)>) {
        let first = stage > 0 && block == 0;
        let dim = if first { self.embed_dim_per_stage[stage - 1] } else { self.embed_dim_per_stage[stage] };
        let dim_out = self.embed_dim_per_stage[stage];
        let window = if first { self.window_size_per_stage[stage - 1] } else { self.window_size_per_stage[stage] };
        let window = if self.global_attention_blocks.contains(&total) { 0 } else { window };
        let pools = stage > 0 && stage <= self.num_query_pool_stages && block == 0;
        let query_stride = pools.then(|| self.query_stride.hw());
        (dim, dim_out, self.num_attention_heads_per_stage[stage], window, query_stride)
    }

    /// MLP hidden width of a block of width `dim_out`.
    pub fn mlp_hidden(&self, dim_out: usize) -> usize {
        (dim_out as f64 * self.mlp_ratio) as usize
    }
}

impl Sam2Config {
    /// `facebook/sam2.1-hiera-large`: Hiera 144 wide, 2 heads, stages [2, 6, 36, 4],
    /// global attention at blocks [23, 33, 43], windows [8, 4, 16, 8], 7x7 background
    /// position grid; FPN 256; 1024x1024 input. (transformers defaults elsewhere.)
    pub fn hiera_large() -> Self {
        let mut cfg = Sam2Config::default();
        let bb = &mut cfg.vision_config.backbone_config;
        bb.hidden_size = 144;
        bb.blocks_per_stage = vec![2, 6, 36, 4];
        bb.embed_dim_per_stage = vec![144, 288, 576, 1152];
        bb.num_attention_heads_per_stage = vec![2, 4, 8, 16];
        bb.window_size_per_stage = vec![8, 4, 16, 8];
        bb.global_attention_blocks = vec![23, 33, 43];
        bb.window_positional_embedding_background_size = [7, 7];
        cfg.vision_config.backbone_channel_list = vec![1152, 576, 288, 144];
        cfg
    }

    /// The model input side `S` (pixel_values are `[B, 3, S, S]`): the prompt encoder's image size.
    pub fn input_size(&self) -> usize {
        self.prompt_encoder_config.image_size.hw().0
    }

    /// The image-embedding grid `(h, w)` = prompt `image_size // patch_size`.
    pub fn embedding_grid(&self) -> (usize, usize) {
        let (ih, iw) = self.prompt_encoder_config.image_size.hw();
        let (ph, pw) = self.prompt_encoder_config.patch_size.hw();
        (ih / ph.max(1), iw / pw.max(1))
    }

    /// Checks everything this implementation (and transformers) depends on; `path` names the config.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let err = |field: &str, msg: String| Err(Error::config(path, field, msg));
        if self.model_type != "sam2" && self.model_type != "sam2_video" {
            return err("model_type", format!("expected \"sam2\" or \"sam2_video\", found {:?}", self.model_type));
        }
        let v = &self.vision_config;
        let bb = &v.backbone_config;
        let stages = bb.blocks_per_stage.len();
        if stages < 3 {
            return err("vision_config.backbone_config.blocks_per_stage", format!("need at least 3 stages, found {stages}"));
        }
        for (name, len) in [
            ("embed_dim_per_stage", bb.embed_dim_per_stage.len()),
            ("num_attention_heads_per_stage", bb.num_attention_heads_per_stage.len()),
            ("window_size_per_stage", bb.window_size_per_stage.len()),
        ] {
            if len != stages {
                return err(&format!("vision_config.backbone_config.{name}"), format!("has {len} entries, blocks_per_stage has {stages}"));
            }
        }
        if bb.blocks_per_stage.contains(&0) {
            return err("vision_config.backbone_config.blocks_per_stage", "every stage needs at least one block".into());
        }
        if bb.hidden_size != bb.embed_dim_per_stage[0] {
            return err(
                "vision_config.backbone_config.hidden_size",
                format!("must equal embed_dim_per_stage[0] = {}, found {}", bb.embed_dim_per_stage[0], bb.hidden_size),
            );
        }
        if bb.window_size_per_stage[0] == 0 {
            return err("vision_config.backbone_config.window_size_per_stage", "window_size_per_stage[0] must be positive (it sizes pos_embed_window)".into());
        }
        let (qh, qw) = bb.query_stride.hw();
        if qh == 0 || qw == 0 {
            return err("vision_config.backbone_config.query_stride", "must be positive".into());
        }
        let (kh, kw) = bb.patch_kernel_size.hw();
        let (sh, sw) = bb.patch_stride.hw();
        if kh == 0 || kw == 0 || sh == 0 || sw == 0 {
            return err("vision_config.backbone_config.patch_kernel_size", "patch kernel and stride must be positive".into());
        }
        if Activation::from_name(&bb.hidden_act).is_none() {
            return err("vision_config.backbone_config.hidden_act", format!("unsupported activation {:?}", bb.hidden_act));
        }
        let bg = bb.window_positional_embedding_background_size;
        if bg[0] == 0 || bg[1] == 0 {
            return err("vision_config.backbone_config.window_positional_embedding_background_size", "must be positive".into());
        }
        for (i, (s, b)) in bb.block_positions().into_iter().enumerate() {
            let (dim, dim_out, heads, window, qs) = bb.block_layout(s, b, i);
            if heads == 0 || dim_out % heads != 0 {
                return err(
                    "vision_config.backbone_config.num_attention_heads_per_stage",
                    format!("stage {s}: width {dim_out} is not a positive multiple of {heads} heads"),
                );
            }
            if let Some((qh, _)) = qs {
                if dim == dim_out {
                    // transformers only pools the residual through the projection that a width change brings.
                    return err(
                        "vision_config.backbone_config.embed_dim_per_stage",
                        format!("stage {s} pools its queries, so its width must differ from the previous stage's ({dim})"),
                    );
                }
                if window / qh == 0 {
                    return err(
                        "vision_config.backbone_config.global_attention_blocks",
                        format!("block {i} pools its queries with window {window}: transformers needs a window of at least the query stride {qh} there (no global attention)"),
                    );
                }
            }
        }
        if v.backbone_channel_list.len() != stages {
            return err("vision_config.backbone_channel_list", format!("has {} entries, the trunk has {stages} stages", v.backbone_channel_list.len()));
        }
        for (j, &c) in v.backbone_channel_list.iter().enumerate() {
            if c != bb.embed_dim_per_stage[stages - 1 - j] {
                return err(
                    "vision_config.backbone_channel_list",
                    format!("entry {j} is {c}, but stage {} is {} wide (the list runs from the last stage)", stages - 1 - j, bb.embed_dim_per_stage[stages - 1 - j]),
                );
            }
        }
        if v.num_feature_levels != 3 {
            return err("vision_config.num_feature_levels", format!("the mask decoder needs exactly 3 levels, found {}", v.num_feature_levels));
        }
        if v.backbone_feature_sizes.len() != 3 {
            return err("vision_config.backbone_feature_sizes", format!("need 3 sizes, found {}", v.backbone_feature_sizes.len()));
        }
        if v.fpn_kernel_size == 0 || v.fpn_stride == 0 {
            return err("vision_config.fpn_kernel_size", "neck kernel and stride must be positive".into());
        }
        let pe = &self.prompt_encoder_config;
        let md = &self.mask_decoder_config;
        let c = v.fpn_hidden_size;
        if pe.hidden_size != c || md.hidden_size != c {
            return err(
                "mask_decoder_config.hidden_size",
                format!("prompt encoder ({}) and mask decoder ({}) must be as wide as the FPN ({c})", pe.hidden_size, md.hidden_size),
            );
        }
        if !c.is_multiple_of(8) || c < 8 {
            return err("vision_config.fpn_hidden_size", format!("must be a positive multiple of 8, found {c}"));
        }
        if !pe.hidden_size.is_multiple_of(2) {
            return err("prompt_encoder_config.hidden_size", "must be even".into());
        }
        if pe.num_point_embeddings < 4 {
            return err("prompt_encoder_config.num_point_embeddings", format!("box corners use rows 2 and 3; found {}", pe.num_point_embeddings));
        }
        let (ih, iw) = pe.image_size.hw();
        if ih != iw || ih == 0 {
            return err("prompt_encoder_config.image_size", format!("must be square and positive, found {ih}x{iw}"));
        }
        let (ph, pw) = pe.patch_size.hw();
        if ph == 0 || pw == 0 {
            return err("prompt_encoder_config.patch_size", "must be positive".into());
        }
        if v.backbone_feature_sizes[2] != [self.embedding_grid().0, self.embedding_grid().1] {
            return err(
                "vision_config.backbone_feature_sizes",
                format!("the lowest level {:?} must be the prompt encoder's grid {:?}", v.backbone_feature_sizes[2], self.embedding_grid()),
            );
        }
        let internal = md.hidden_size / md.attention_downsample_rate.max(1);
        if md.attention_downsample_rate == 0 || md.num_attention_heads == 0 || !internal.is_multiple_of(md.num_attention_heads) || !c.is_multiple_of(md.num_attention_heads) {
            return err(
                "mask_decoder_config.num_attention_heads",
                format!("{} heads do not divide the attention widths {c} and {internal}", md.num_attention_heads),
            );
        }
        if md.num_multimask_outputs == 0 && md.dynamic_multimask_via_stability {
            return err("mask_decoder_config.num_multimask_outputs", "the stability fallback needs multimask outputs".into());
        }
        if md.iou_head_depth == 0 {
            return err("mask_decoder_config.iou_head_depth", "must be positive".into());
        }
        Ok(())
    }
}

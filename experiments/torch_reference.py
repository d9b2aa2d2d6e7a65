"""The original ForceSight network and loss in plain PyTorch, with the original state-dict names.

This mirrors the released model (timm 0.6.13 VisionTransformer + classifier-free-guidance-pytorch
0.2.2 cross-attention conditioner; see REFERENCE §2, §3, §10) closely enough that
`model_best.pth` loads into it strictly. It serves three purposes: the equivalence target for
`fsjax.weights.convert_original` and `fsjax.weights.augreg`, a loader for the original
checkpoint, and the PyTorch speed baseline in GPU benchmarks.

Layout conventions are the original's: images (B, 4, H, W) BGR-D in [0, 1], text tokens are the T5
`last_hidden_state` (B, L, 768) with a bool mask, and `forward` returns the original flat vector
[affordance H*W | depth H*W | force 3 | grip 1 | timestep 4 | width 1 | yaw 1].
"""
import dataclasses

import torch
import torch.nn.functional as F
from torch import nn


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
  """Sizes of the original network (defaults: the released ViT-L/16 model)."""
  width: int = 1024
  depth: int = 24
  num_heads: int = 16
  mlp_dim: int = 4096
  patch_size: int = 16
  image_size: int = 224
  in_chans: int = 4
  text_dim: int = 768          # T5 d_model
  context_dim: int = 768       # width after `to_latent_dims`
  cross_attn_heads: int = 8
  cross_attn_head_dim: int = 64
  decoder_channels: tuple = (512, 256, 128)
  head_hidden: int = 256
  num_timesteps: int = 4
  text_conditioning: bool = True   # False: the "w/o text cond." ablation

  @property
  def grid(self) -> int:
    return self.image_size // self.patch_size


# --------------------------------------------------------------------------- timm ViT (0.6.13 names)
class Attention(nn.Module):
  def __init__(self, dim, num_heads):
    super().__init__()
    self.num_heads, self.scale = num_heads, (dim // num_heads) ** -0.5
    self.qkv = nn.Linear(dim, dim * 3, bias=True)
    self.proj = nn.Linear(dim, dim)

  def forward(self, x):
    b, n, c = x.shape
    qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.unbind(0)
    attn = ((q @ k.transpose(-2, -1)) * self.scale).softmax(dim=-1)
    return self.proj((attn @ v).transpose(1, 2).reshape(b, n, c))


class Mlp(nn.Module):
  def __init__(self, dim, hidden):
    super().__init__()
    self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

  def forward(self, x):
    return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
  def __init__(self, dim, num_heads, mlp_dim):
    super().__init__()
    self.norm1, self.attn = nn.LayerNorm(dim, eps=1e-6), Attention(dim, num_heads)
    self.norm2, self.mlp = nn.LayerNorm(dim, eps=1e-6), Mlp(dim, mlp_dim)

  def forward(self, x):
    x = x + self.attn(self.norm1(x))
    return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
  def __init__(self, patch_size, in_chans, dim):
    super().__init__()
    # The original swaps timm's 3-channel conv for a bias-free 4-channel one.
    self.proj = nn.Conv2d(in_chans, dim, patch_size, stride=patch_size, bias=False)

  def forward(self, x):
    return self.proj(x).flatten(2).transpose(1, 2)


class VisionTransformer(nn.Module):
  """timm's VisionTransformer without its head; `forward_features` -> normalised (B, 1+N, D)."""

  def __init__(self, cfg: ReferenceConfig):
    super().__init__()
    self.patch_embed = PatchEmbed(cfg.patch_size, cfg.in_chans, cfg.width)
    self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
    self.pos_embed = nn.Parameter(torch.randn(1, cfg.grid ** 2 + 1, cfg.width) * .02)
    self.blocks = nn.ModuleList(Block(cfg.width, cfg.num_heads, cfg.mlp_dim)
                                for _ in range(cfg.depth))
    self.norm = nn.LayerNorm(cfg.width, eps=1e-6)

  def embed(self, x):
    x = self.patch_embed(x)
    return torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed

  def forward_features(self, x):
    x = self.embed(x)
    for block in self.blocks:
      x = block(x)
    return self.norm(x)


class RGBDViT(nn.Module):
  def __init__(self, cfg):
    super().__init__()
    self.model = VisionTransformer(cfg)


# ------------------------------------------------- text conditioning (classifier-free-guidance names)
class CrossAttention(nn.Module):
  """Multi-query cross-attention: 8 query heads share one key/value head, plus one null k/v."""

  def __init__(self, dim, context_dim, heads, head_dim):
    super().__init__()
    self.heads, self.scale = heads, head_dim ** -0.5
    self.norm, self.context_norm = nn.LayerNorm(dim), nn.LayerNorm(context_dim)
    self.null_kv = nn.Parameter(torch.randn(2, 1, head_dim))
    self.to_q = nn.Linear(dim, heads * head_dim, bias=False)
    self.to_kv = nn.Linear(context_dim, head_dim * 2, bias=False)
    self.to_out = nn.Linear(heads * head_dim, dim, bias=False)

  def forward(self, x, context, mask):
    b, n, _ = x.shape
    q = self.to_q(self.norm(x)).reshape(b, n, self.heads, -1).transpose(1, 2)  # (b, h, n, d)
    k, v = self.to_kv(self.context_norm(context)).chunk(2, dim=-1)             # (b, l, d)
    null_k, null_v = self.null_kv.unsqueeze(1).expand(-1, b, -1, -1).unbind(0)
    k, v = torch.cat([null_k, k], dim=1), torch.cat([null_v, v], dim=1)
    mask = F.pad(mask, (1, 0), value=True)[:, None, None, :]
    sim = torch.einsum("bhid,bjd->bhij", q, k) * self.scale
    sim = sim.masked_fill(~mask, -torch.finfo(sim.dtype).max)
    out = torch.einsum("bhij,bjd->bhid", sim.softmax(dim=-1), v)
    return self.to_out(out.transpose(1, 2).reshape(b, n, -1))


class CrossAttentionBlock(nn.Module):
  def __init__(self, *args):
    super().__init__()
    self.attn = CrossAttention(*args)

  def forward(self, x, context, mask):
    return x + self.attn(x, context, mask)


class AttentionTextConditioner(nn.Module):
  def __init__(self, cfg: ReferenceConfig):
    super().__init__()
    self.to_latent_dims = nn.ModuleList([nn.Linear(cfg.text_dim, cfg.context_dim)])
    self.conditioners = nn.ModuleList(
        CrossAttentionBlock(cfg.width, cfg.context_dim, cfg.cross_attn_heads,
                            cfg.cross_attn_head_dim) for _ in range(cfg.depth))

  def context(self, text_tokens, text_mask):
    keep = text_mask[..., None]
    latent = self.to_latent_dims[0](text_tokens.masked_fill(~keep, 0.))
    return latent.masked_fill(~keep, 0.)


# ------------------------------------------------------------------------------- decoders and heads
class ConvDecoder(nn.Module):
  """Patch tokens -> (B, 1, H, W) by four stride-2 transposed convs. `image_model` is the shared ViT,
  held here as in the original, which is why its tensors appear again under this prefix."""

  def __init__(self, cfg: ReferenceConfig, image_model: RGBDViT):
    super().__init__()
    self.image_model = image_model
    chans = (cfg.width,) + tuple(cfg.decoder_channels) + (1,)
    layers = []
    for i, (c_in, c_out) in enumerate(zip(chans[:-1], chans[1:])):
      layers.append(nn.ConvTranspose2d(c_in, c_out, 3, stride=2, padding=1, output_padding=1))
      if i < len(chans) - 2:
        layers.append(nn.ReLU())
    self.up = nn.Sequential(*layers)

  def forward(self, patch_tokens):
    b, n, c = patch_tokens.shape
    side = int(round(n ** 0.5))
    return self.up(patch_tokens.transpose(1, 2).reshape(b, c, side, side))


def _mlp(dim, hidden, out):
  return nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, out))


class ForceSightReference(nn.Module):
  """The original `ConditionedVisionTransformer` (xattn, pixel-space output) as one nn.Module."""

  def __init__(self, cfg: ReferenceConfig = ReferenceConfig()):
    super().__init__()
    self.cfg = cfg
    self.vit_model = RGBDViT(cfg)
    self.text_conditioner = AttentionTextConditioner(cfg)
    d, h = cfg.width, cfg.head_hidden
    self.mlp_fingertips = _mlp(d, h, 6)  # in the checkpoint, unused by the pixel-space model
    self.mlp_force = _mlp(d, h, 3)
    self.mlp_grip_force = _mlp(d, h, 1)
    self.classifier = _mlp(d, h, cfg.num_timesteps)
    self.mlp_width = _mlp(d, h, 1)
    self.mlp_yaw = _mlp(d, h, 1)
    self.pixel_decoder = ConvDecoder(cfg, self.vit_model)
    self.depth_decoder = ConvDecoder(cfg, self.vit_model)

  def forward(self, rgbd, text_tokens, text_mask):
    vit = self.vit_model.model
    x = vit.embed(rgbd)
    context = self.text_conditioner.context(text_tokens, text_mask)
    for block, cond in zip(vit.blocks, self.text_conditioner.conditioners):
      x = block(x)
      if self.cfg.text_conditioning:
        x = cond(x, context, text_mask)
    x = vit.norm(x)
    patches = x[:, 1:]
    pooled = patches.mean(dim=1)
    b = x.shape[0]
    return torch.cat([
        self.pixel_decoder(patches).reshape(b, -1), self.depth_decoder(patches).reshape(b, -1),
        self.mlp_force(pooled), self.mlp_grip_force(pooled), self.classifier(pooled),
        self.mlp_width(pooled), self.mlp_yaw(pooled)], dim=1)


def split_outputs(vec: torch.Tensor, image_size: int, num_timesteps: int = 4) -> dict:
  """The original flat output -> named tensors (affordance/depth (B, H, W), heads (B, k))."""
  sizes = dict(affordance=image_size ** 2, depth=image_size ** 2, force=3, grip_force=1,
               timestep=num_timesteps, width=1, yaw=1)
  parts = dict(zip(sizes, vec.split(list(sizes.values()), dim=1)))
  for k in ("affordance", "depth"):
    parts[k] = parts[k].reshape(-1, image_size, image_size)
  return parts


# ----------------------------------------------------------------------------------- original loss
LOSS_WEIGHTS = dict(affordance=1.0, depth=50000.0, force=0.2, grip_force=0.2, timestep=0.1,
                    width=0.2, yaw=0.2)


def sigmoid_focal_loss(logits, targets, alpha=0.25, gamma=2.0):
  """torchvision's sigmoid_focal_loss with reduction='mean'."""
  p = torch.sigmoid(logits)
  ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
  p_t = p * targets + (1 - p) * (1 - targets)
  alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
  return (alpha_t * ce * (1 - p_t) ** gamma).mean()


def original_loss(pred: dict, target: dict, pos_weight: float = 100.0):
  """The original training loss on `split_outputs` tensors.

  target: affordance (B,H,W) binary circle map; depth (B,H,W) ray distance in 1e-4*65535 m units
  inside the circle, 0 elsewhere; force (B,3) N; grip_force, width, yaw (B,1); timestep (B,) int.
  Returns (total, dict of unweighted parts).
  """
  aff = target["affordance"].float()
  parts = dict(
      affordance=F.binary_cross_entropy_with_logits(
          pred["affordance"], aff, pos_weight=torch.tensor(pos_weight, dtype=aff.dtype)),
      depth=(pred["depth"] * (aff != 0) - target["depth"]).abs().mean(),
      force=F.mse_loss(pred["force"], target["force"]),
      grip_force=F.mse_loss(pred["grip_force"], target["grip_force"]),
      timestep=sigmoid_focal_loss(
          pred["timestep"], F.one_hot(target["timestep"].long(), pred["timestep"].shape[1]).float()),
      width=F.mse_loss(pred["width"], target["width"]),
      yaw=F.mse_loss(pred["yaw"], target["yaw"]))
  total = sum(LOSS_WEIGHTS[k] * v for k, v in parts.items())
  return total, parts


# -------------------------------------------------------------------------- AugReg .npz (timm way)
@torch.no_grad()
def load_augreg_npz(vit: VisionTransformer, npz: dict) -> None:
  """Loads a vision_transformer-layout `.npz` as timm's `_load_weights` does, then widens the
  patch kernel to RGB-D as the original does (channel 3 = mean of RGB, RGB bias dropped)."""
  t = lambda a: torch.as_tensor(a, dtype=torch.float32)
  kernel = t(npz["embedding/kernel"]).permute(3, 2, 0, 1)  # HWIO -> OIHW
  vit.patch_embed.proj.weight.copy_(torch.cat([kernel, kernel.mean(1, keepdim=True)], 1)
                                    if vit.patch_embed.proj.weight.shape[1] == 4 else kernel)
  vit.cls_token.copy_(t(npz["cls"]))
  vit.pos_embed.copy_(t(npz["Transformer/posembed_input/pos_embedding"]))
  vit.norm.weight.copy_(t(npz["Transformer/encoder_norm/scale"]))
  vit.norm.bias.copy_(t(npz["Transformer/encoder_norm/bias"]))
  for i, block in enumerate(vit.blocks):
    p = f"Transformer/encoderblock_{i}/"
    mha = p + "MultiHeadDotProductAttention_1/"
    block.norm1.weight.copy_(t(npz[p + "LayerNorm_0/scale"]))
    block.norm1.bias.copy_(t(npz[p + "LayerNorm_0/bias"]))
    block.attn.qkv.weight.copy_(torch.cat(
        [t(npz[f"{mha}{n}/kernel"]).flatten(1).T for n in ("query", "key", "value")]))
    block.attn.qkv.bias.copy_(torch.cat(
        [t(npz[f"{mha}{n}/bias"]).reshape(-1) for n in ("query", "key", "value")]))
    block.attn.proj.weight.copy_(t(npz[mha + "out/kernel"]).permute(2, 0, 1).flatten(1))
    block.attn.proj.bias.copy_(t(npz[mha + "out/bias"]))
    block.norm2.weight.copy_(t(npz[p + "LayerNorm_2/scale"]))
    block.norm2.bias.copy_(t(npz[p + "LayerNorm_2/bias"]))
    for r, fc in enumerate((block.mlp.fc1, block.mlp.fc2)):
      fc.weight.copy_(t(npz[f"{p}MlpBlock_3/Dense_{r}/kernel"]).T)
      fc.bias.copy_(t(npz[f"{p}MlpBlock_3/Dense_{r}/bias"]))

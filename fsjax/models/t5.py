"""T5 encoder in Flax (v1.1 by default), loaded from a local Hugging Face folder.

The original ForceSight conditions on the token-level `last_hidden_state` of a frozen
google/t5-v1_1-base encoder. This module re-implements that encoder (RMSNorm without bias or mean
subtraction, bucketed relative position bias computed once and shared by every layer, unscaled
dot-product attention, gated-GELU feed-forward, no biases, final norm) and reads the weights of
`T5EncoderModel`/`T5ForConditionalGeneration` from `model.safetensors`.

A folder is prepared once, with network access, by:
  from transformers import AutoTokenizer, T5EncoderModel
  T5EncoderModel.from_pretrained('google/t5-v1_1-base').save_pretrained(DIR)
  AutoTokenizer.from_pretrained('google/t5-v1_1-base').save_pretrained(DIR)
"""
import json
import math
import os
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file

from fsjax.models import text

_ACTIVATIONS: dict[str, Callable] = {
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
    "relu": jax.nn.relu,
}


class RMSNorm(nn.Module):
  eps: float

  @nn.compact
  def __call__(self, x):
    scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
    variance = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
    return scale * (x * jax.lax.rsqrt(variance + self.eps))


def relative_position_bucket(relative_position, num_buckets: int, max_distance: int):
  """Bidirectional T5 buckets: half per sign, exact up to num_buckets/4, then log-spaced."""
  num_buckets //= 2
  buckets = (relative_position > 0).astype(jnp.int32) * num_buckets
  distance = jnp.abs(relative_position)
  max_exact = num_buckets // 2
  # Clamp before the log so that distance 0 does not produce -inf (it is masked by is_small).
  log_ratio = jnp.log(jnp.maximum(distance, 1).astype(jnp.float32) / max_exact)
  large = max_exact + (log_ratio / math.log(max_distance / max_exact)
                       * (num_buckets - max_exact)).astype(jnp.int32)
  large = jnp.minimum(large, num_buckets - 1)
  return buckets + jnp.where(distance < max_exact, distance, large)


class SelfAttention(nn.Module):
  num_heads: int
  head_dim: int

  @nn.compact
  def __call__(self, x, bias):
    dense = lambda n, name: nn.Dense(n, use_bias=False, name=name)
    inner = self.num_heads * self.head_dim
    split = lambda t: t.reshape(t.shape[:2] + (self.num_heads, self.head_dim))
    q, k, v = (split(dense(inner, n)(x)) for n in ("q", "k", "v"))
    # T5 folds the 1/sqrt(d) scale into its initialisation: scores are plain dot products.
    scores = jnp.einsum("bqhd,bkhd->bhqk", q, k) + bias
    weights = jax.nn.softmax(scores.astype(jnp.float32), axis=-1)
    out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(x.shape[:2] + (inner,))
    return dense(x.shape[-1], "o")(out)


class FeedForward(nn.Module):
  d_ff: int
  activation: str
  gated: bool

  @nn.compact
  def __call__(self, x):
    act = _ACTIVATIONS[self.activation]
    if self.gated:
      h = act(nn.Dense(self.d_ff, use_bias=False, name="wi_0")(x))
      h = h * nn.Dense(self.d_ff, use_bias=False, name="wi_1")(x)
    else:
      h = act(nn.Dense(self.d_ff, use_bias=False, name="wi")(x))
    return nn.Dense(x.shape[-1], use_bias=False, name="wo")(h)


class T5EncoderModule(nn.Module):
  """`__call__(input_ids (B,L) int, attention_mask (B,L) bool) -> last_hidden_state (B,L,d)`."""
  vocab_size: int
  d_model: int
  d_kv: int
  d_ff: int
  num_layers: int
  num_heads: int
  num_buckets: int = 32
  max_distance: int = 128
  eps: float = 1e-6
  activation: str = "gelu_new"
  gated: bool = True

  @nn.compact
  def __call__(self, input_ids, attention_mask):
    x = nn.Embed(self.vocab_size, self.d_model, name="embed_tokens")(input_ids)
    length = input_ids.shape[1]
    positions = jnp.arange(length)
    buckets = relative_position_bucket(positions[None, :] - positions[:, None],
                                       self.num_buckets, self.max_distance)
    rel = nn.Embed(self.num_buckets, self.num_heads, name="relative_attention_bias")(buckets)
    bias = jnp.transpose(rel, (2, 0, 1))[None]  # (1, H, Lq, Lk)
    neg = jnp.finfo(jnp.float32).min
    bias = bias + jnp.where(attention_mask[:, None, None, :], 0.0, neg)
    for i in range(self.num_layers):
      h = RMSNorm(self.eps, name=f"block_{i}_attention_norm")(x)
      x = x + SelfAttention(self.num_heads, self.d_kv, name=f"block_{i}_attention")(h, bias)
      h = RMSNorm(self.eps, name=f"block_{i}_ff_norm")(x)
      x = x + FeedForward(self.d_ff, self.activation, self.gated, name=f"block_{i}_ff")(h)
    return RMSNorm(self.eps, name="final_norm")(x)


def module_from_hf_config(cfg: dict) -> T5EncoderModule:
  proj = cfg.get("feed_forward_proj", "relu")
  gated = proj.startswith("gated-")
  activation = cfg.get("dense_act_fn") or proj.split("-")[-1]
  if proj == "gated-gelu":  # as transformers' T5Config: v1.1 means the tanh approximation
    activation = "gelu_new"
  if activation not in _ACTIVATIONS:
    raise ValueError(f"unsupported T5 activation {activation!r}; known: {sorted(_ACTIVATIONS)}")
  return T5EncoderModule(
      vocab_size=cfg["vocab_size"], d_model=cfg["d_model"], d_kv=cfg["d_kv"], d_ff=cfg["d_ff"],
      num_layers=cfg["num_layers"], num_heads=cfg["num_heads"],
      num_buckets=cfg.get("relative_attention_num_buckets", 32),
      max_distance=cfg.get("relative_attention_max_distance", 128),
      eps=cfg.get("layer_norm_epsilon", 1e-6), activation=activation, gated=gated)


def params_from_hf_state(state: dict, module: T5EncoderModule) -> dict:
  """Maps HF tensor names (Linear weights are (out, in)) onto this module's params."""
  state = {k.removeprefix("encoder."): v for k, v in state.items()
           if not k.startswith(("decoder.", "lm_head."))}
  used, missing = set(), []

  def take(name, transpose=False):
    if name not in state:
      missing.append(name)
      return None
    used.add(name)
    return jnp.asarray(state[name].T if transpose else state[name], jnp.float32)

  embed_name = "embed_tokens.weight" if "embed_tokens.weight" in state else "shared.weight"
  used.update({"embed_tokens.weight", "shared.weight"} & set(state))
  p = {"embed_tokens": {"embedding": take(embed_name)},
       "relative_attention_bias": {"embedding": take(
           "block.0.layer.0.SelfAttention.relative_attention_bias.weight")},
       "final_norm": {"scale": take("final_layer_norm.weight")}}
  ff_names = ("wi_0", "wi_1", "wo") if module.gated else ("wi", "wo")
  for i in range(module.num_layers):
    b = f"block.{i}.layer"
    p[f"block_{i}_attention_norm"] = {"scale": take(f"{b}.0.layer_norm.weight")}
    p[f"block_{i}_attention"] = {n: {"kernel": take(f"{b}.0.SelfAttention.{n}.weight", True)}
                                 for n in ("q", "k", "v", "o")}
    p[f"block_{i}_ff_norm"] = {"scale": take(f"{b}.1.layer_norm.weight")}
    p[f"block_{i}_ff"] = {n: {"kernel": take(f"{b}.1.DenseReluDense.{n}.weight", True)}
                          for n in ff_names}
  extra = sorted(set(state) - used)
  if missing or extra:
    raise ValueError(f"T5 weights do not match the config: missing {missing}, unexpected {extra}")
  expected = jax.eval_shape(module.init, jax.random.PRNGKey(0), jnp.zeros((1, 2), jnp.int32),
                            jnp.ones((1, 2), bool))["params"]
  wrong = [f"{jax.tree_util.keystr(path)}: {a.shape} != {b.shape}" for (path, a), b in zip(
      jax.tree_util.tree_leaves_with_path(p), jax.tree_util.tree_leaves(expected))
           if a.shape != b.shape]
  if wrong:
    raise ValueError("T5 weights have wrong shapes: " + "; ".join(wrong))
  return p


def _load_state(path: str) -> dict:
  single = os.path.join(path, "model.safetensors")
  index = os.path.join(path, "model.safetensors.index.json")
  if os.path.exists(single):
    return load_file(single)
  if os.path.exists(index):
    with open(index) as f:
      shards = sorted(set(json.load(f)["weight_map"].values()))
    state = {}
    for shard in shards:
      state.update(load_file(os.path.join(path, shard)))
    return state
  raise FileNotFoundError(
      f"{path} has no model.safetensors; re-save the model with "
      "`T5EncoderModel.from_pretrained(...).save_pretrained(DIR)` (transformers writes safetensors)")


class _Tokenizer:
  """`__call__(prompts) -> list of id lists`, each ending with the EOS token (id 1 in T5)."""

  def __init__(self, path: str):
    json_path, spm_path = os.path.join(path, "tokenizer.json"), os.path.join(path, "spiece.model")
    if os.path.exists(json_path):
      from tokenizers import Tokenizer
      self._tok = Tokenizer.from_file(json_path)
      self._tok.no_padding()
      self._tok.no_truncation()
      self._encode = lambda prompts: [e.ids for e in self._tok.encode_batch(prompts)]
    elif os.path.exists(spm_path):
      try:
        import sentencepiece
      except ImportError as e:
        raise ImportError(f"{path} has only spiece.model: `pip install sentencepiece`, or save a "
                          "tokenizer.json with AutoTokenizer.save_pretrained") from e
      sp = sentencepiece.SentencePieceProcessor(model_file=spm_path)
      self._encode = lambda prompts: [sp.encode(p) + [sp.eos_id()] for p in prompts]
    else:
      raise FileNotFoundError(f"{path} has neither tokenizer.json nor spiece.model")

  def __call__(self, prompts: Sequence[str]) -> list[list[int]]:
    return self._encode(list(prompts))


class T5Encoder(text.CachedTextEncoder):
  """Frozen T5 text encoder with the TextEncoder interface.

  `encode(prompts) -> (tokens float32 (N, max_length, d_model), mask bool (N, max_length))`;
  padded rows are zero (as the original zeroes them before its projection) and prompts longer
  than max_length are truncated with their EOS kept. Encodings are cached per prompt.
  """

  def __init__(self, module: T5EncoderModule, params: dict, tokenizer, max_length: int):
    super().__init__()
    self.module, self.params, self.tokenizer = module, params, tokenizer
    self.dim, self.max_length = module.d_model, max_length
    self._apply = jax.jit(module.apply)

  @classmethod
  def from_pretrained(cls, path: str, max_length: int = 256) -> "T5Encoder":
    config_path = os.path.join(path, "config.json")
    if not os.path.exists(config_path):
      raise FileNotFoundError(f"{path!r} is not a Hugging Face T5 folder: no config.json "
                              "(set text.path)")
    with open(config_path) as f:
      module = module_from_hf_config(json.load(f))
    params = params_from_hf_state(_load_state(path), module)
    return cls(module, {"params": params}, _Tokenizer(path), max_length)

  def tokenize(self, prompts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """-> (ids int32 (N, max_length), mask bool (N, max_length)), pad id 0."""
    ids = np.zeros((len(prompts), self.max_length), np.int32)
    mask = np.zeros((len(prompts), self.max_length), bool)
    for row, seq in enumerate(self.tokenizer(prompts)):
      if len(seq) > self.max_length:
        seq = seq[:self.max_length - 1] + seq[-1:]
      ids[row, :len(seq)], mask[row, :len(seq)] = seq, True
    return ids, mask

  def _encode_batch(self, prompts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    ids, mask = self.tokenize(prompts)
    hidden = np.asarray(self._apply(self.params, ids, mask), np.float32)
    return np.where(mask[..., None], hidden, 0.0).astype(np.float32), mask

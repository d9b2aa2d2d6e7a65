"""Original-checkpoint conversion: a random torch reference model, saved, converted to an fsjax
checkpoint and reloaded through the trainer's loader, gives the same outputs on the same input."""
import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
from tokenizers import Tokenizer, models, pre_tokenizers, processors  # noqa: E402

from experiments import torch_reference as ref  # noqa: E402
from fsjax import checkpoints  # noqa: E402
from fsjax.models import forcesight, t5  # noqa: E402
from fsjax.weights import convert_original as conv  # noqa: E402

TINY = ref.ReferenceConfig(width=96, depth=3, num_heads=3, mlp_dim=384, patch_size=16,
                           image_size=64, text_dim=40, context_dim=48, cross_attn_heads=2,
                           cross_attn_head_dim=16, decoder_channels=(24, 12, 8), head_hidden=32)
WORDS = ["<pad>", "</s>", "<unk>", "pick", "up", "the", "apple", ",", "grasp", "open", "drawer",
         "pull", "lift"]
PROMPTS = ["pick up the apple, grasp", "open the drawer, pull", "pick up the apple, lift"]


def _tiny_t5(path):
  config = transformers.T5Config(vocab_size=len(WORDS), d_model=TINY.text_dim, d_kv=8, d_ff=64,
                                 num_layers=2, num_heads=4, feed_forward_proj="gated-gelu")
  torch.manual_seed(1)
  transformers.T5EncoderModel(config).save_pretrained(path)
  tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
  tok.pre_tokenizer = pre_tokenizers.Whitespace()
  tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
  tok.save(str(path / "tokenizer.json"))


def _random_reference():
  torch.manual_seed(0)
  model = ref.ForceSightReference(TINY).eval()
  with torch.no_grad():  # perturb everything so LayerNorms and biases are not at their defaults
    for p in model.parameters():
      p.add_(0.05 * torch.randn_like(p))
  return model


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
  root = tmp_path_factory.mktemp("convert")
  model = _random_reference()
  torch.save(model.state_dict(), root / "model_best.pth")
  (root / "t5").mkdir()
  _tiny_t5(root / "t5")
  conv.convert(str(root / "model_best.pth"), str(root / "out"), t5_path=str(root / "t5"),
               max_text_length=16)
  config = checkpoints.load_checkpoint_config(str(root / "out"))
  params, step = checkpoints.load_params(str(root / "out"), config)
  return model, config, params, step


def test_outputs_match_the_original(converted):
  model, config, params, step = converted
  assert step == 0
  encoder = t5.T5Encoder.from_pretrained(config.text.path, config.text.max_length)
  tokens, mask = encoder.encode(PROMPTS)
  rng = np.random.default_rng(0)
  rgb = rng.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
  z16 = rng.integers(1000, 10000, (3, 64, 64))
  x = np.asarray(forcesight.preprocess(rgb, z16 * 1e-4, config))
  # The original's input: cv2 BGR / 255 and the raw z16 / 65535.
  original_x = np.concatenate([rgb[..., ::-1] / 255.0, z16[..., None] / 65535.0], -1)
  np.testing.assert_allclose(x, original_x, rtol=1e-5, atol=1e-6)

  ours = jax.jit(forcesight.build_model(config).apply)({"params": params}, x, tokens, mask)
  with torch.no_grad():
    vec = model(torch.from_numpy(x.copy()).permute(0, 3, 1, 2), torch.from_numpy(tokens),
                torch.from_numpy(mask))
  theirs = {k: v.numpy() for k, v in ref.split_outputs(vec, TINY.image_size).items()}
  pairs = [("affordance_logits", "affordance"), ("depth", "depth"), ("applied_force", "force"),
           ("primitive_logits", "timestep")]
  for a, b in pairs:
    np.testing.assert_allclose(np.asarray(getattr(ours, a)), theirs[b], atol=1e-4, rtol=1e-4)
  for a, b in [("grip_force", "grip_force"), ("width", "width"), ("yaw", "yaw")]:
    np.testing.assert_allclose(np.asarray(getattr(ours, a)), theirs[b][:, 0], atol=1e-4, rtol=1e-4)


def test_config_records_the_original_conventions(converted):
  _, config, _, _ = converted
  m = config.model
  assert (m.variant, m.image_size, m.channel_order) == ("Mu/16", 64, "bgr")
  assert (m.context_dim, m.cross_attn_heads, m.cross_attn_head_dim) == (48, 2, 16)
  assert tuple(m.decoder_channels) == (24, 12, 8) and m.head_hidden == 32
  assert config.text.encoder == "t5" and config.text.max_length == 16
  assert m.depth_output_scale * 0.3 == pytest.approx(0.0458, abs=1e-4)  # REFERENCE §3
  assert m.depth_scale * 0.5 == pytest.approx(5000 / 65535)             # 0.5 m = 5000 z16


def test_full_size_config_from_shapes():
  with torch.device("meta"):
    shapes = ref.ForceSightReference().state_dict()
  state = {k: np.broadcast_to(np.float32(0), tuple(v.shape)) for k, v in shapes.items()}
  config = conv.config_from_state_dict(state)
  m = config.model
  assert (m.variant, m.image_size, m.context_dim) == ("L/16", 224, 768)
  assert (m.cross_attn_heads, m.cross_attn_head_dim, m.num_primitives) == (8, 64, 4)
  assert tuple(m.decoder_channels) == (512, 256, 128) and m.head_hidden == 256
  with pytest.raises(ValueError, match="--image_size 112"):
    conv.config_from_state_dict(state, image_size=112)


def test_missing_extra_and_inconsistent_keys_are_listed():
  state = {k: v.numpy() for k, v in _random_reference().state_dict().items()}
  config = conv.config_from_state_dict(state)
  bad = dict(state)
  del bad["mlp_yaw.2.bias"]
  bad["mlp_pitch.0.weight"] = np.zeros((3, 3), np.float32)
  with pytest.raises(ValueError) as e:
    conv.convert_state_dict(bad, config.model)
  assert "missing ['mlp_yaw.2.bias']" in str(e.value)
  assert "unexpected ['mlp_pitch.0.weight']" in str(e.value)
  bad = dict(state)
  bad["mlp_force.2.weight"] = np.zeros((4, 32), np.float32)
  with pytest.raises(ValueError, match=r"mis-shaped \[\"\['applied_force'\]\['Dense_1'\]"):
    conv.convert_state_dict(bad, config.model)
  bad = dict(state)
  key = "depth_decoder.image_model.model.norm.bias"
  bad[key] = bad[key] + 1.0
  with pytest.raises(ValueError, match="differs"):
    conv.convert_state_dict(bad, config.model)

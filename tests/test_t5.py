"""The Flax T5 encoder against transformers' PyTorch T5EncoderModel on a tiny random config."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
from tokenizers import Tokenizer, models, pre_tokenizers, processors  # noqa: E402

from fsjax.models import t5, text  # noqa: E402

WORDS = ["<pad>", "</s>", "<unk>", "pick", "up", "the", "apple", "grasp", "open", "drawer", "pull",
         ",", "lift", "cup", "place", "in", "trash", "approach"]


def _write_tokenizer(path):
  tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="<unk>"))
  tok.pre_tokenizer = pre_tokenizers.Whitespace()
  tok.post_processor = processors.TemplateProcessing(single="$A </s>",
                                                     special_tokens=[("</s>", 1)])
  tok.save(str(path / "tokenizer.json"))


@pytest.fixture(scope="module", params=["gated-gelu", "relu"])
def hf_folder(request, tmp_path_factory):
  path = tmp_path_factory.mktemp(f"t5_{request.param}")
  config = transformers.T5Config(
      vocab_size=len(WORDS) + 6, d_model=32, d_kv=8, d_ff=48, num_layers=3, num_heads=4,
      relative_attention_num_buckets=8, relative_attention_max_distance=16,
      feed_forward_proj=request.param, dropout_rate=0.0)
  torch.manual_seed(0)
  model = transformers.T5EncoderModel(config).eval()
  model.save_pretrained(path)
  _write_tokenizer(path)
  return path, model


def _hf_hidden(model, ids, mask):
  with torch.no_grad():
    out = model(input_ids=torch.as_tensor(ids, dtype=torch.long),
                attention_mask=torch.as_tensor(mask, dtype=torch.long))
  return out.last_hidden_state.numpy()


def test_hidden_states_match_transformers(hf_folder):
  path, model = hf_folder
  enc = t5.T5Encoder.from_pretrained(str(path), max_length=40)
  rng = np.random.default_rng(0)
  ids = rng.integers(2, len(WORDS) + 6, size=(3, 40)).astype(np.int32)  # > max_distance apart
  mask = np.ones_like(ids, bool)
  mask[1, 25:] = False
  mask[2, 7:] = False
  ours = np.asarray(enc.module.apply(enc.params, ids, mask))
  ref = _hf_hidden(model, ids, mask)
  np.testing.assert_allclose(ours[mask], ref[mask], atol=1e-5, rtol=1e-5)


def test_encode_pads_masks_and_caches(hf_folder):
  path, model = hf_folder
  enc = t5.T5Encoder.from_pretrained(str(path), max_length=12)
  prompts = ["pick up the apple, grasp", "open the drawer, pull", "pick up the apple, grasp"]
  tokens, mask = enc.encode(prompts)
  assert tokens.shape == (3, 12, 32) and tokens.dtype == np.float32
  assert mask.dtype == bool and mask.sum(1).tolist() == [7, 6, 7]
  assert np.all(tokens[~mask] == 0.0)
  assert set(enc._cache) == set(prompts)
  ids, _ = enc.tokenize(prompts[:1])
  assert ids[0, 6] == 1  # EOS appended
  # padding='longest' in the original: an unpadded HF run gives the same valid rows.
  ref = _hf_hidden(model, ids[:, :7], np.ones((1, 7), bool))
  np.testing.assert_allclose(tokens[0, :7], ref[0], atol=1e-5, rtol=1e-5)
  np.testing.assert_array_equal(tokens[0], enc.encode([prompts[0]])[0][0])


def test_truncation_keeps_eos(hf_folder):
  path, _ = hf_folder
  enc = t5.T5Encoder.from_pretrained(str(path), max_length=4)
  ids, mask = enc.tokenize(["pick up the apple, grasp"])
  assert ids.tolist() == [[3, 4, 5, 1]] and mask.all()


def test_bucket_matches_transformers():
  rel = np.arange(-300, 300)[None, :]
  ours = np.asarray(t5.relative_position_bucket(rel, 32, 128))
  ref = transformers.models.t5.modeling_t5.T5Attention._relative_position_bucket(
      torch.as_tensor(rel), bidirectional=True, num_buckets=32, max_distance=128).numpy()
  np.testing.assert_array_equal(ours, ref)


def test_mismatched_weights_are_listed(hf_folder, tmp_path):
  path, _ = hf_folder
  with open(path / "config.json") as f:
    cfg = json.load(f)
  cfg["num_layers"] += 1
  module = t5.module_from_hf_config(cfg)
  with pytest.raises(ValueError, match=r"missing \['block\.3\.layer\.0\.layer_norm\.weight'"):
    t5.params_from_hf_state(t5._load_state(str(path)), module)
  with pytest.raises(FileNotFoundError, match="config.json"):
    t5.T5Encoder.from_pretrained(str(tmp_path))
  enc = t5.T5Encoder.from_pretrained(str(path), max_length=8)
  assert isinstance(enc, text.TextEncoder) and enc.encode([])[0].shape == (0, 8, 32)

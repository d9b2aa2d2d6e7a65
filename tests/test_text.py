"""Text encoders: MiniLM in JAX against the published similarities and HF BERT, cache, PromptTable."""
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from fsjax.models import text

QUICKSTART = ["The weather is lovely today.", "It's so sunny outside!", "He drove to the stadium."]


@pytest.fixture(scope="module")
def minilm():
  return text.MiniLMEncoder(max_length=16)


def test_sentence_similarities_match_the_published_quickstart(minilm):
  emb = minilm.sentence_embedding(QUICKSTART)
  sim = emb @ emb.T
  np.testing.assert_allclose([sim[0, 1], sim[0, 2], sim[1, 2]], [0.6660, 0.1046, 0.1411], atol=1e-3)
  np.testing.assert_allclose(np.linalg.norm(emb, axis=-1), 1.0, rtol=1e-5)


def test_token_embeddings_match_hf_bert(minilm):
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  model = transformers.BertModel.from_pretrained(str(text.minilm_model_dir())).eval()
  tokens, mask = minilm.encode(QUICKSTART[:2])
  ids, _ = minilm._tokenize(QUICKSTART[:2])
  with torch.no_grad():
    ref = model(input_ids=torch.from_numpy(ids.astype(np.int64)),
                attention_mask=torch.from_numpy(mask.astype(np.int64))).last_hidden_state.numpy()
  np.testing.assert_allclose(tokens[mask], ref[mask], atol=2e-4)


def test_encode_pads_truncates_and_zeroes_padding(minilm):
  long_prompt = " ".join(["apple"] * 40)
  tokens, mask = minilm.encode(["pick up the apple, grasp", long_prompt])
  assert tokens.shape == (2, 16, 384) and tokens.dtype == np.float32
  assert mask.shape == (2, 16) and mask.dtype == bool
  # [CLS] pick up the apple , grasp [SEP] = 8 tokens; the long prompt fills all 16.
  assert mask.sum(1).tolist() == [8, 16]
  assert (tokens[0, 8:] == 0).all() and np.abs(tokens[0, :8]).sum(-1).min() > 0
  with pytest.raises(TypeError):
    minilm.encode("a single string")


def test_encode_caches_each_distinct_prompt(minilm):
  calls = []
  original = minilm._encode_batch

  def counting(prompts):
    calls.append(list(prompts))
    return original(prompts)

  minilm._encode_batch = counting
  try:
    a, _ = minilm.encode(["open the drawer, pull", "open the drawer, pull", "place in trash, approach"])
    b, _ = minilm.encode(["place in trash, approach", "open the drawer, pull"])
  finally:
    del minilm._encode_batch
  assert calls == [["open the drawer, pull", "place in trash, approach"]]
  np.testing.assert_array_equal(a[0], a[1])
  np.testing.assert_array_equal(b[::-1], a[1:])
  empty, empty_mask = minilm.encode([])
  assert empty.shape == (0, 16, 384) and empty_mask.shape == (0, 16)


def test_prompt_table_gathers_by_id_inside_jit(minilm):
  prompts = ["pick up the cup, lift", "turn off the light switch, push", "pick up the cup, lift"]
  table = text.PromptTable(minilm, prompts)
  assert len(table) == 2 and table.tokens.shape == (2, 16, 384) and table.mask.shape == (2, 16)
  assert table.index("turn off the light switch, push") == 1
  ids = table.indices(["turn off the light switch, push", "pick up the cup, lift"])
  tokens, mask = jax.jit(table.gather)(jnp.asarray(ids))
  expected, expected_mask = minilm.encode(["turn off the light switch, push", "pick up the cup, lift"])
  np.testing.assert_array_equal(tokens, expected)
  np.testing.assert_array_equal(mask, expected_mask)
  with pytest.raises(KeyError, match="not in the table"):
    table.index("fly to the moon, done")
  assert isinstance(minilm, text.TextEncoder)


def test_build_text_encoder_by_name():
  cfg = ml_collections.ConfigDict(dict(encoder="minilm", path="", max_length=8))
  encoder = text.build_text_encoder(cfg)
  assert isinstance(encoder, text.MiniLMEncoder) and encoder.dim == 384 and encoder.max_length == 8
  cfg.encoder = "clip"
  with pytest.raises(ValueError, match="Unknown text.encoder"):
    text.build_text_encoder(cfg)
  cfg.encoder, cfg.max_length = "minilm", 1000
  with pytest.raises(ValueError, match="max_length"):
    text.build_text_encoder(cfg)

"""The oracle check's batching and table, with a stand-in for the (slow to compile) MJX runner."""
import numpy as np

from envs import expert
from experiments import oracle


class _RecordingRunner:
  """Succeeds on even episode ids; records what it was asked to run."""
  calls = []

  def __init__(self, controller):
    self.use_forces = controller.use_forces

  def run(self, seed, task_ids, split_ids, episode_ids, goal_error=0.0):
    self.calls.append((self.use_forces, goal_error, seed, list(task_ids), list(split_ids),
                       list(episode_ids)))
    ok = (np.asarray(episode_ids) % 2 == 0) & (self.use_forces or goal_error == 0)
    return expert.EpisodeResult(success=ok, primitives_done=np.zeros(len(ok), np.int32),
                                diverged=np.zeros(len(ok), bool))


def _run(monkeypatch, **kwargs):
  _RecordingRunner.calls = []
  monkeypatch.setattr(expert, "EpisodeRunner", _RecordingRunner)
  results = oracle.run_oracle(["pick_keys", "open_drawer"], episodes=3, split="test", seed=7,
                              goal_errors=(0.0, 0.01), **kwargs)
  return results, list(_RecordingRunner.calls)


def test_mixed_and_per_task_batches_run_the_same_scenes(monkeypatch):
  per_task, per_task_calls = _run(monkeypatch)
  mixed, mixed_calls = _run(monkeypatch, mix_tasks=True, batch=4)
  assert per_task == mixed
  scenes = lambda calls: sorted((f, e, t, i) for f, e, _, ts, _, ids in calls
                                for t, i in zip(ts, ids))
  assert scenes(per_task_calls) == scenes(mixed_calls)
  assert all(seed == 7 and set(splits) == {1} for _, _, seed, _, splits, _ in mixed_calls)
  # 6 episodes per arm in batches of at most 4, balanced (3 + 3: one compiled shape).
  assert sorted({len(ids) for *_, ids in mixed_calls}) == [3]
  keys = per_task["pick_keys"]
  # Episode ids 1000 t + e: keys is task 2 (ids 2000-2002: two even), the drawer task 9.
  assert keys["forces"] == (2, 3) and keys["no forces"] == (2, 3)
  assert keys["forces, 1 cm err"] == (2, 3) and keys["no forces, 1 cm err"] == (0, 3)


def test_table_has_a_row_per_task_and_the_totals():
  table = oracle.format_table({"pick_keys": {"forces": (3, 4), "no forces": (1, 4)},
                               "open_drawer": {"forces": (4, 4), "no forces": (0, 4)}})
  lines = table.splitlines()
  assert lines[0].split("|")[1].strip() == "forces"
  assert "pick_keys" in lines[2] and "75.0%" in lines[2] and "25.0%" in lines[2]
  assert lines[-1].startswith("all") and "7/8" in lines[-1] and "1/8" in lines[-1]

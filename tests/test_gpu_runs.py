"""The GPU runs of experiments/run_gpu_benchmarks.sh ask only for flags their scripts define.

A device call is rare and costs minutes to start, so a run that dies on an unknown flag or a
misspelt value is caught here, on the CPU, by parsing each run's command line with its script's
own absl flags (one process per script: each defines its own `--batches`).
"""
import collections
import json
import pathlib
import re
import shlex
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "run_gpu_benchmarks.sh"
# One entry of the script's `runs` array:
# "LIMIT NAME [env VAR=VALUE...] python3 [-m] MODULE-OR-PATH FLAGS..."
RUN = re.compile(r'^\s*"(\d+) (\w+) (?:env (?:\w+=\S* )+)?python3 (?:-m )?(\S+)((?: --\S+)*)"$',
                 re.M)

_PARSE = """
import importlib, json, sys
from absl import flags
module = importlib.import_module(sys.argv[1])
getattr(module, "define_flags", lambda: None)()  # a script that defines its flags when it runs
for line in json.loads(sys.argv[2]):
  flags.FLAGS.unparse_flags()
  flags.FLAGS(["run"] + line)
"""


def gpu_runs():
  runs = [(int(limit), name, target, shlex.split(args))
          for limit, name, target, args in RUN.findall(SCRIPT.read_text())]
  if not runs:
    raise AssertionError(f"no runs found in {SCRIPT}")
  return runs


def module_of(target: str) -> str:
  return target[:-len(".py")].replace("/", ".") if target.endswith(".py") else target


def test_the_runs_are_all_read_and_fit_a_device_call():
  runs = gpu_runs()
  text = SCRIPT.read_text()
  assert len(runs) == text.count(" python3 "), "a run the pattern did not read"
  assert all(0 < limit <= 600 for limit, *_ in runs)  # a device call runs at most 600 s
  assert len({name for _, name, _, _ in runs}) == len(runs)


@pytest.mark.parametrize("module", sorted({module_of(t) for _, _, t, _ in gpu_runs()}))
def test_every_run_parses_with_its_scripts_flags(module):
  lines = [args for _, _, target, args in gpu_runs() if module_of(target) == module]
  done = subprocess.run([sys.executable, "-c", _PARSE, module, json.dumps(lines)], cwd=REPO,
                        capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-2000:]


def test_the_runs_name_known_variants():
  """List flags whose values the scripts check only when they reach that row, minutes in."""
  from experiments import bench_common
  from fsjax.models import heads, vit
  dtypes, convs = set(vit.DTYPES), set(heads.CONV_IMPLS)
  known = {"--dtypes": dtypes, "--dtype": dtypes, "--attention": set(vit.ATTENTION_IMPLS),
           "--conv_impls": convs, "--conv_impl": convs, "--remat_policies": set(vit.REMAT_POLICIES),
           "--lean_backward": {"true", "false"}}
  asked = collections.defaultdict(set)
  for *_, args in gpu_runs():
    for arg in args:
      flag, _, value = arg.partition("=")
      if flag in known:
        asked[flag].update(value.split(","))
      if flag == "--solvers":
        bench_common.parse_solvers(value.split(","))  # raises on a bad pair
  assert set(asked) == set(known), sorted(asked)
  for flag, values in asked.items():
    assert values <= known[flag], (flag, values - known[flag])

"""The prompts of the closed loop: "<task>, <primitive>" for every task, and each task's ids.

A rollout embeds its prompts once (a `fsjax.models.text.PromptTable`) and looks up the prompt
of each env's current primitive by id, so the table must hold every task x primitive prompt.
"""
from typing import Sequence

import numpy as np

from envs import tasks as tasks_lib
from fsjax.text_prompts import primitive_prompt


def task_prompts(task_names: Sequence[str] = tasks_lib.TASK_NAMES) -> list:
  """Every "<task>, <primitive>" prompt of the given tasks, in task then primitive order."""
  tasks = [tasks_lib.TASKS[tasks_lib.task_id(n)] for n in task_names]
  return [primitive_prompt(t.prompt, p) for t in tasks for p in t.primitives]


def prompt_vocabulary(dataset_prompts: Sequence[str]) -> tuple:
  """(prompts for the PromptTable, rollout prompts the model never saw in training).

  The table starts with the dataset's prompts in their stored order (the ids the model was trained
  with) and appends any task x primitive prompt the dataset lacks.
  """
  known = list(dict.fromkeys(dataset_prompts))
  unseen = [p for p in task_prompts() if p not in known]
  return known + unseen, unseen


def prompt_id_grid(prompts: Sequence[str]) -> np.ndarray:
  """(NUM_TASKS, MAX_PRIMITIVES) int32 table ids of each task's primitive prompts (padded)."""
  ids = {p: i for i, p in enumerate(prompts)}
  grid = np.zeros((tasks_lib.NUM_TASKS, tasks_lib.MAX_PRIMITIVES), np.int32)
  for t, task in enumerate(tasks_lib.TASKS):
    row = [ids[primitive_prompt(task.prompt, p)] for p in task.primitives]
    grid[t] = row + [row[-1]] * (tasks_lib.MAX_PRIMITIVES - len(row))
  return grid

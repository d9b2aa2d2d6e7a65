"""The model's text input: one prompt per primitive of a task, as the original's dataset writes it.

Kept free of the data and model packages' imports: the dataset schema checks every example's
prompt with it, and the closed loop builds its prompt table with it, so both sides agree.
"""


def primitive_prompt(task: str, primitive: str) -> str:
  """"<task>, <primitive>": every example's "prompt" is this of its "task" and "primitive"."""
  return f"{task}, {primitive}"

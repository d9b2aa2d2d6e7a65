"""Row-wise kernels partitioned over whatever mesh axes split their rows.

A Pallas call is opaque to XLA's partitioner: over a data-parallel mesh it would gather the whole
batch's activations onto every device and run the kernel there. A row-wise op needs no such
thing. `over_rows(fn, arg_kinds, out_kinds)` wraps `fn` in `custom_partitioning`, so that each
device runs `fn` on its own rows, with the (features,) vectors replicated; a vector output is a
sum over the rows, so each device's share is summed over the row axes (`psum`). On one device the
wrapper is inlined: the same program as `fn`.

Kinds, one letter an array: 'r' for rows first ((rows,), (rows, features), or any rank with the
rows first), 'v' for a (features,) vector. Only the rows are split: a sharded feature axis (or
any other axis after the rows) is gathered first.
"""
import functools

import jax
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding, PartitionSpec as P


def _rule(arg_kinds, arg_ndims, out_kinds, out_ndims):
  """(the sharding rule, the factors to replicate). A (rows, features) array's features and a
  vector are one factor, c; the axes after the rows of a higher-rank array are factors of its
  own, named by its place (a1_2: the second axis after the rows of the second array)."""
  replicated = []  # in their order in the rule, as the rule's verifier needs them

  def factors(place, kind, ndim):
    if kind == "v" or ndim == 2:
      if "c" not in replicated:
        replicated.append("c")
      return "c" if kind == "v" else "r c"
    names = [f"a{place}_{axis}" for axis in range(1, ndim)]
    replicated.extend(names)
    return " ".join(["r", *names])

  kinds, ndims = arg_kinds + out_kinds, arg_ndims + out_ndims
  each = [factors(place, k, n) for place, (k, n) in enumerate(zip(kinds, ndims))]
  rule = f"{', '.join(each[:len(arg_kinds)])} -> {', '.join(each[len(arg_kinds):])}"
  return rule, tuple(replicated)


def _row_axes(arg_shapes):
  """The mesh axes that split the first argument's rows (None: not split)."""
  sharding = arg_shapes[0].sharding
  spec = getattr(sharding, "spec", ())
  return spec[0] if len(spec) else None


def _shardings(mesh, kinds, shapes, row_axes):
  def one(kind, shape):
    if kind == "v":
      return NamedSharding(mesh, P())
    return NamedSharding(mesh, P(row_axes, *([None] * (len(shape.shape) - 1))))
  return tuple(one(k, s) for k, s in zip(kinds, shapes))


@functools.lru_cache(maxsize=None)
def _wrapped(fn, static: tuple, arg_kinds: str, out_kinds: str, arg_ndims: tuple,
             out_ndims: tuple):
  keywords = dict(static)

  def positional(*args):  # custom_partitioning binds positional arguments only
    return fn(*args, **keywords)

  op = custom_partitioning(positional)

  def partition(mesh, arg_shapes, result_shape):
    row_axes = _row_axes(arg_shapes)

    def per_shard(*args):
      outs = positional(*args)
      if row_axes is None:
        return outs
      return tuple(jax.lax.psum(o, row_axes) if k == "v" else o for k, o in zip(out_kinds, outs))

    return (mesh, per_shard, _shardings(mesh, out_kinds, result_shape, row_axes),
            _shardings(mesh, arg_kinds, arg_shapes, row_axes))

  def infer(mesh, arg_shapes, result_shape):
    return _shardings(mesh, out_kinds, result_shape, _row_axes(arg_shapes))

  rule, replicated = _rule(arg_kinds, arg_ndims, out_kinds, out_ndims)
  op.def_partition(partition=partition, infer_sharding_from_operands=infer,
                   sharding_rule=rule, need_replication_factors=replicated)
  return op


def over_rows(fn, arg_kinds: str, out_kinds: str, **static):
  """`fn(*arrays, **static) -> tuple of arrays`, partitioned over the rows (module docstring).
  The wrapper is built once for each function, static keywords (hashable) and ranks."""
  if set(arg_kinds + out_kinds) - {"r", "v"}:
    raise ValueError(f"kinds are 'r' (rows first) or 'v' (a vector): {arg_kinds!r}, {out_kinds!r}")

  def call(*args):
    if len(args) != len(arg_kinds):
      raise ValueError(f"{len(args)} arrays for {len(arg_kinds)} kinds ({arg_kinds!r})")
    out_ndims = tuple(o.ndim for o in jax.eval_shape(functools.partial(fn, **static), *args))
    if len(out_ndims) != len(out_kinds):
      raise ValueError(f"{len(out_ndims)} outputs for {len(out_kinds)} kinds ({out_kinds!r})")
    op = _wrapped(fn, tuple(sorted(static.items())), arg_kinds, out_kinds,
                  tuple(a.ndim for a in args), out_ndims)
    return op(*args)
  return call

"""Model weights as .npz: the bytes repeat, and a model loaded abstractly holds exactly the saved arrays."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vipra_jax.train.params_io import load_npz_model, state_to_npz


class Net(nnx.Module):
    def __init__(self, width: int, *, rngs: nnx.Rngs):
        self.inp = nnx.Linear(3, width, rngs=rngs)
        self.norm = nnx.LayerNorm(width, rngs=rngs)
        self.out = nnx.Linear(width, 2, rngs=rngs)

    def __call__(self, x):
        return self.out(self.norm(self.inp(x)))


def test_an_abstractly_loaded_model_holds_the_saved_arrays_and_computes_the_same(tmp_path):
    trained = Net(8, rngs=nnx.Rngs(3))
    trained.out.bias[...] = jnp.arange(2.0)  # not an initial value
    payload = state_to_npz(nnx.state(trained))
    assert payload == state_to_npz(nnx.state(trained))  # deterministic bytes
    path = tmp_path / "params.npz"
    path.write_bytes(payload)

    loaded = load_npz_model(lambda: Net(8, rngs=nnx.Rngs(0)), path)  # another seed: only the file's values count
    leaves = jax.tree.leaves(nnx.state(loaded))
    assert leaves and all(isinstance(x, jax.Array) for x in leaves)  # nothing abstract is left
    for a, b in zip(jax.tree.leaves(nnx.state(trained)), leaves, strict=True):
        np.testing.assert_array_equal(a, b)
    x = jnp.ones((4, 3))
    np.testing.assert_array_equal(loaded(x), trained(x))


def test_a_file_of_another_shape_or_missing_arrays_is_refused_by_name(tmp_path):
    path = tmp_path / "params.npz"
    path.write_bytes(state_to_npz(nnx.state(Net(8, rngs=nnx.Rngs(0)))))
    with pytest.raises(ValueError, match=r"params.npz: inp/bias has shape \(8,\), the model needs \(16,\)"):
        load_npz_model(lambda: Net(16, rngs=nnx.Rngs(0)), path)
    state = nnx.to_pure_dict(nnx.state(Net(8, rngs=nnx.Rngs(0))))
    del state["norm"]
    np.savez(path, **{f"{k}/{n}": v for k, d in state.items() for n, v in d.items()})
    with pytest.raises(ValueError, match="params.npz: lacks 2 arrays the model needs, e.g. 'norm/bias'"):
        load_npz_model(lambda: Net(8, rngs=nnx.Rngs(0)), path)

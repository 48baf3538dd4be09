"""f_vis and J_c against an independent NumPy forward pass; shapes of the reference architecture."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vrlpap_jax.models import (
    ModelConfig,
    cast_params,
    flatten_size,
    init_params,
    model_functions,
    normalise_patches,
    param_shapes,
)

FORWARD_TOL = 1e-4  # float32 XLA convolutions vs float64 NumPy
BF16_TOL = 0.05  # relative: bf16 compute vs float32 on the same params
SMALL = ModelConfig(conv_features=(4, 8), dense_features=(16, 12), cost_features=(8, 8, 4))
SMALL_PX = 16


@pytest.fixture(scope="module")
def small():
    params = init_params(jax.random.key(3), SMALL_PX, SMALL)
    # Non-trivial PReLU slopes and biases so the reference check exercises them.
    params = jax.tree.map(lambda x: x + 0.05 * jnp.sign(x + 1e-3), params)
    patches = np.random.default_rng(0).integers(0, 256, (5, SMALL_PX, SMALL_PX, 3), dtype=np.uint8)
    return params, model_functions(SMALL_PX, SMALL), patches


def numpy_forward(params, patches: np.ndarray, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Reference f_vis and J_c in float64 NumPy: VALID cross-correlation, PReLU, 2x2 max-pool."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    x = patches.astype(np.float64) / 127.5 - 1.0
    k = config.kernel_size

    def prelu(v, slope):
        return np.where(v >= 0, v, slope * v)

    for i in range(len(config.conv_features)):
        w, b = p["vis"]["convs"][i]["kernel"], p["vis"]["convs"][i]["bias"]
        n, h, wd, _ = x.shape
        out = np.zeros((n, h - k + 1, wd - k + 1, w.shape[-1]))
        for di in range(k):
            for dj in range(k):
                out += np.einsum("nhwc,co->nhwo", x[:, di:di + h - k + 1, dj:dj + wd - k + 1], w[di, dj])
        out = prelu(out + b, p["vis"]["conv_acts"][i]["negative_slope"])
        s = out.shape[1] // 2
        x = out[:, :2 * s, :2 * s].reshape(n, s, 2, s, 2, -1).max(axis=(2, 4))
    x = x.reshape(len(x), -1)
    denses = p["vis"]["denses"]
    for i in range(len(denses)):
        x = x @ denses[i]["kernel"] + denses[i]["bias"]
        if i < len(denses) - 1:
            x = prelu(x, p["vis"]["dense_acts"][i]["negative_slope"])
    phi = x
    layers = list(p["cost"]["layers"].values())
    for layer in layers[:-1]:
        x = np.maximum(x @ layer["kernel"] + layer["bias"], 0.0)
    x = x @ layers[-1]["kernel"] + layers[-1]["bias"]
    x = np.logaddexp(x, 0.0) if config.cost_output == "softplus" else np.maximum(x, 0.0)
    return phi, x[:, 0]


def test_reference_architecture_shapes():
    config = ModelConfig()
    assert flatten_size(40, config) == 3136
    shapes = param_shapes(jax.eval_shape(lambda: init_params(jax.random.key(0), 40, config)))
    assert shapes["vis/convs/0/kernel"] == [5, 5, 3, 32]
    assert shapes["vis/convs/1/kernel"] == [5, 5, 32, 64]
    assert [shapes[f"vis/denses/{i}/kernel"] for i in range(3)] == [[3136, 256], [256, 256], [256, 6]]
    assert [shapes[f"cost/layers/{i}/kernel"] for i in range(4)] == [[6, 32], [32, 32], [32, 16], [16, 1]]


def test_forward_matches_numpy_reference(small):
    params, fns, patches = small
    phi_ref, cost_ref = numpy_forward(params, patches, SMALL)
    phi = np.asarray(fns.embed(params, patches))
    np.testing.assert_allclose(phi, phi_ref, atol=FORWARD_TOL, rtol=FORWARD_TOL)
    np.testing.assert_allclose(np.asarray(fns.cost(params, patches)), cost_ref, atol=FORWARD_TOL, rtol=FORWARD_TOL)


def test_softplus_cost_output_matches_numpy_and_keeps_a_gradient_below_zero(small):
    params, _, patches = small
    config = dataclasses.replace(SMALL, cost_output="softplus")
    fns = model_functions(SMALL_PX, config)
    _, cost_ref = numpy_forward(params, patches, config)
    np.testing.assert_allclose(np.asarray(fns.cost(params, patches)), cost_ref, atol=FORWARD_TOL, rtol=FORWARD_TOL)
    phi = jnp.asarray(np.random.default_rng(1).normal(0, 50, (200, SMALL.embedding_dim)), jnp.float32)
    grads = jax.grad(lambda p: jnp.sum(fns.cost_of_embedding(p, phi)))(params)["cost"]
    relu_grads = jax.grad(lambda p: jnp.sum(model_functions(SMALL_PX, SMALL).cost_of_embedding(p, phi)))(params)
    assert np.all(np.asarray(fns.cost_of_embedding(params, phi)) > 0.0)
    last = len(SMALL.cost_features)  # the output layer
    assert abs(float(grads["layers"][last]["bias"][0])) > abs(float(relu_grads["cost"]["layers"][last]["bias"][0]))


def test_a_zero_initialised_cost_head_starts_every_embedding_at_one_cost_with_a_gradient():
    config = dataclasses.replace(SMALL, cost_output="softplus", cost_head_init="zero")
    params = init_params(jax.random.key(3), SMALL_PX, config)
    fns = model_functions(SMALL_PX, config)
    phi = jnp.asarray(np.random.default_rng(2).normal(0, 20, (200, SMALL.embedding_dim)), jnp.float32)
    start = np.logaddexp(config.cost_bias_init, 0.0)
    np.testing.assert_allclose(np.asarray(fns.cost_of_embedding(params, phi)), start, rtol=1e-6)
    last = len(SMALL.cost_features)
    def bias_gradient(x):
        return jax.grad(lambda p: fns.cost_of_embedding(p, x[None])[0])(params)["cost"]["layers"][last]["bias"][0]
    # d cost / d bias = sigmoid(bias) for every embedding: none starts in the softplus's flat tail.
    np.testing.assert_allclose(np.asarray(jax.vmap(bias_gradient)(phi)), 1 / (1 + np.exp(-config.cost_bias_init)),
                               rtol=1e-6)
    # Only the last kernel differs from the random head's: f_vis and J_c's hidden layers are the same draw.
    random_head = init_params(jax.random.key(3), SMALL_PX, SMALL)
    same = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), params, random_head)
    assert same["cost"]["layers"][last]["kernel"] is False
    same["cost"]["layers"][last]["kernel"] = True
    assert all(jax.tree.leaves(same))


def test_a_checkpoint_from_before_a_model_field_existed_has_that_field_s_default():
    from vrlpap_jax.checkpoint import ArchitectureError, check_architecture

    old = {"model": {k: v for k, v in dataclasses.asdict(SMALL).items() if k != "cost_output"}, "patch_px": 16}
    check_architecture("run", old, {"model": dataclasses.asdict(SMALL), "patch_px": 16})
    with pytest.raises(ArchitectureError, match="cost_output"):
        check_architecture("run", old, {"model": dataclasses.asdict(dataclasses.replace(SMALL, cost_output="softplus")),
                                        "patch_px": 16})


def test_uint8_and_float_inputs_agree_and_normalisation_is_inside(small):
    params, fns, patches = small
    np.testing.assert_allclose(fns.embed(params, patches), fns.embed(params, patches.astype(np.float32)), atol=1e-6)
    assert float(normalise_patches(jnp.array([0, 255], jnp.uint8)).min()) == -1.0
    assert float(normalise_patches(jnp.array([0, 255], jnp.uint8)).max()) == 1.0


def test_jit_vmap_and_cost_composition(small):
    params, fns, patches = small
    batch = fns.cost(params, patches)
    np.testing.assert_allclose(jax.jit(fns.cost)(params, patches), batch, atol=1e-6)
    single = jax.vmap(lambda p: fns.cost(params, p[None])[0])(jnp.asarray(patches))
    np.testing.assert_allclose(single, batch, atol=1e-5)
    np.testing.assert_allclose(fns.cost_of_embedding(params, fns.embed(params, patches)), batch, atol=1e-6)
    assert np.all(np.asarray(batch) >= 0.0)


def test_costs_are_never_negative_even_for_negative_pre_activations(small):
    params, fns, _ = small
    phi = jnp.asarray(np.random.default_rng(1).normal(0, 50, (200, SMALL.embedding_dim)), jnp.float32)
    costs = np.asarray(fns.cost_of_embedding(params, phi))
    assert costs.min() >= 0.0 and np.any(costs == 0.0)


def test_bfloat16_compute_is_close_to_float32(small):
    params, fns, patches = small
    full = np.asarray(fns.embed(params, patches))
    half = np.asarray(fns.embed(cast_params(params, jnp.bfloat16), patches))
    assert half.dtype == np.float32
    assert np.linalg.norm(half - full) <= BF16_TOL * np.linalg.norm(full)


def test_patches_too_small_for_the_network_are_rejected():
    with pytest.raises(ValueError, match="too small"):
        init_params(jax.random.key(0), 12, ModelConfig())

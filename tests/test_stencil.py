"""The stencil product (diffffd._stencil.factor_product): a JAX primitive whose transpose
applies the transposed tables built on the host (docs/method.md §Evaluation in JAX).

The value and the transpose are checked against a dense matrix built entry by entry from the
factor (padded rows, padded widths, renumbered and padded columns, the assembled layout),
the derivatives through :meth:`Surface.evaluate` with ``check_grads`` (order 2, float64), and
a least-squares fit through optimistix (whose linear solvers batch and transpose the JVP)
against the dense least-squares solution."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from diffffd import ControlMesh, Surface, mesh_from_points, set_interpolating
from diffffd._errors import DiffffdError
from diffffd._stencil import (
    Factor,
    FactorArrays,
    Padding,
    factor_arrays,
    factor_product,
    transposed_sizes,
)
from diffffd._surface import evaluate_map


@st.composite
def padded_factors(draw):
    """A random factor (some zero weights, repeated columns) and padding for it: rows and
    widths at least the blocks' own, an injective column map into more input rows, the
    assembled layout or not, and a transposed width and rest length that fit."""
    n_in = draw(st.integers(1, 7))
    blocks = []
    for _ in range(draw(st.integers(1, 3))):
        k, r = draw(st.integers(1, 4)), draw(st.integers(1, 5))
        cols = np.array(draw(st.lists(st.integers(0, n_in - 1), min_size=k * r, max_size=k * r)))
        w = np.array(draw(st.lists(st.sampled_from([0.0, 0.25, -0.5, 1.0, 0.375]),
                                   min_size=k * r, max_size=k * r)))  # fmt: skip
        blocks.append((cols.reshape(k, r), w.reshape(k, r)))
    factor = Factor(tuple(c for c, _ in blocks), tuple(w for _, w in blocks), n_in)
    rows = [c.shape[1] + draw(st.integers(0, 3)) for c, _ in blocks]
    widths = [c.shape[0] + draw(st.integers(0, 2)) for c, _ in blocks]
    n_pad = n_in + draw(st.integers(0, 3))
    col_map = np.array(
        draw(st.lists(st.integers(0, n_pad - 1), min_size=n_in, max_size=n_in, unique=True))
    )
    counts = np.bincount(np.concatenate([c[w != 0] for c, w in blocks]), minlength=n_in)
    t_width = draw(st.integers(1, max(int(counts.max()), 1) + 1))
    t_rest = int(np.maximum(counts - t_width, 0).sum()) + draw(st.integers(0, 3))
    return factor, {
        "rows": rows,
        "widths": widths,
        "col_map": col_map,
        "n_in": n_pad,
        "assemble": draw(st.booleans()),
        "t_width": t_width,
        "t_rest": t_rest,
    }


def dense(factor: Factor, pad: dict) -> np.ndarray:
    """The padded map as a dense matrix, entry by entry (the slow, obvious oracle)."""
    n_out = sum(pad["rows"])
    out = np.zeros((n_out, pad["n_in"]))
    first = 0
    for b, (c, w) in enumerate(zip(factor.cols, factor.weights, strict=True)):
        k, r = c.shape
        for i in range(r):
            for j in range(k):
                out[first + i, pad["col_map"][c[j, i]]] += w[j, i]
        first += r if pad["assemble"] else pad["rows"][b]
    return out


@settings(max_examples=12)  # (each example compiles its own shapes)
@given(padded_factors(), st.integers(0, 2**31 - 1))
def test_the_product_and_its_transpose_equal_the_dense_map(case, seed):
    factor, pad = case
    arrays = factor_arrays(factor, Padding(**pad))
    d = dense(factor, pad)
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(d.shape[1], 2))
    ct = rng.normal(size=(d.shape[0], 2))
    np.testing.assert_allclose(np.asarray(factor_product(arrays, x)), d @ x, atol=1e-12)
    back = factor_product(arrays, ct, transpose=True)
    np.testing.assert_allclose(np.asarray(back), d.T @ ct, atol=1e-12)
    # the transformations: the JVP is the map, the VJP and linear_transpose its transpose
    f = jax.jit(lambda v: factor_product(arrays, v))
    _, tangent = jax.jvp(f, (jnp.zeros_like(x),), (jnp.asarray(x),))
    np.testing.assert_allclose(np.asarray(tangent), d @ x, atol=1e-12)
    (vjp,) = jax.vjp(f, jnp.asarray(x))[1](jnp.asarray(ct))
    np.testing.assert_allclose(np.asarray(vjp), d.T @ ct, atol=1e-12)
    (lt,) = jax.linear_transpose(f, jnp.asarray(x))(jnp.asarray(ct))
    np.testing.assert_allclose(np.asarray(lt), d.T @ ct, atol=1e-12)
    # the transpose of the transpose is the map again
    g = lambda c: factor_product(arrays, c, transpose=True)  # noqa: E731
    (again,) = jax.linear_transpose(g, jnp.asarray(ct))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(again), d @ x, atol=1e-12)


def test_vmap_of_the_product_its_vjp_and_a_batch_of_tables():
    rng = np.random.default_rng(0)
    factor = Factor((rng.integers(0, 6, (3, 5)),), (rng.normal(size=(3, 5)),), 6)
    pad = {"rows": [7], "widths": [4], "col_map": np.arange(6), "n_in": 6, "assemble": False,
           "t_width": 2, "t_rest": 8}  # fmt: skip
    arrays = factor_arrays(factor, Padding(**pad))
    d = dense(factor, pad)
    xs = jnp.asarray(rng.normal(size=(4, 6, 2)))
    cts = jnp.asarray(rng.normal(size=(4, 7, 2)))
    f = lambda v: factor_product(arrays, v)  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(xs)), np.einsum("ij,bjd->bid", d, xs))
    vjp = jax.jit(jax.vmap(lambda x, c: jax.vjp(f, x)[1](c)[0]))
    np.testing.assert_allclose(np.asarray(vjp(xs, cts)), np.einsum("ji,bjd->bid", d, cts))
    # batched on another axis, and wider than the per-column gathers (4 columns of 3)
    wide = jnp.asarray(rng.normal(size=(6, 3, 4)))
    out = jax.vmap(f, in_axes=2, out_axes=2)(wide)
    np.testing.assert_allclose(np.asarray(out), np.einsum("ij,jdb->idb", d, wide))
    # a batch of tables (two maps of the same shapes) falls back to plain JAX ops
    other = factor_arrays(Factor((rng.integers(0, 6, (3, 5)),), (rng.normal(size=(3, 5)),), 6),
                          Padding(**pad))  # fmt: skip
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), arrays, other)
    ys = jax.vmap(factor_product)(both, xs[:2])
    np.testing.assert_allclose(np.asarray(ys[1]), np.asarray(factor_product(other, xs[1])))
    grads = jax.vmap(jax.grad(lambda a, x: jnp.sum(factor_product(a, x) ** 2), argnums=1))(
        both, xs[:2]
    )
    np.testing.assert_allclose(np.asarray(grads[0]), 2 * d.T @ (d @ np.asarray(xs[0])))


def test_bad_tables_and_inputs_are_refused():
    factor = Factor((np.array([[0, 1, 1]]),), (np.ones((1, 3)),), 2)
    assert transposed_sizes(factor) == (2, 0)
    with pytest.raises(DiffffdError, match="rest entries"):
        factor_arrays(factor, Padding(t_width=1, t_rest=0))
    with pytest.raises(DiffffdError, match="cannot be padded"):
        factor_arrays(factor, Padding(rows=[2]))
    with pytest.raises(DiffffdError, match="`col_map`"):
        factor_arrays(factor, Padding(col_map=np.array([0, 5]), n_in=3))
    arrays = factor_arrays(factor)
    with pytest.raises(DiffffdError, match=r"shape \(2, d\)"):
        factor_product(arrays, jnp.ones((3, 2)))
    with pytest.raises(DiffffdError, match=r"shape \(3, d\).*transposed"):
        factor_product(arrays, jnp.ones((2, 2)), transpose=True)
    assert isinstance(arrays, FactorArrays)


@pytest.fixture(scope="module")
def tagged():
    rng = np.random.default_rng(3)
    mesh = mesh_from_points(rng.uniform(0, 60, (30, 2)))
    return set_interpolating(mesh, [2, 7], tension=[1.4, 0.8], normal=[0.2, -0.3])


@pytest.mark.parametrize("levels", [1])  # (a Loop step and the limit masks: a chain)
def test_second_order_gradients_through_evaluate(tagged, levels):
    s = Surface(tagged, levels=levels)
    rng = np.random.default_rng(levels)
    p = jnp.asarray(tagged.points + rng.normal(0, 0.5, tagged.points.shape))
    t, a = jnp.asarray([1.2, 0.9]), jnp.asarray([0.3, -0.2])
    w = jnp.asarray(rng.normal(size=(s.n_vertices, 2)))

    def padded(p, t, a):  # the padded, bucketed map (Surface.evaluate)
        return jnp.sum(w * jnp.sin(s.evaluate(p, tension=t, normal=a) / 10))

    def plain(p, t, a):  # the unpadded map (evaluate_map)
        return jnp.sum(w * jnp.sin(evaluate_map(s.surface_map(), p, t, a) / 10))

    for f in (padded, plain):
        check_grads(jax.jit(f), (p, t, a), order=2, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


def test_the_vjp_is_the_transposed_stencil_and_vmaps(tagged):
    s = Surface(ControlMesh(tagged.points, tagged.triangles), levels=2)  # no tags: linear
    ghosts = jax.jacfwd(lambda p: s.extended_points(p))(jnp.asarray(tagged.points))
    ext = np.asarray(ghosts).reshape(-1, tagged.n_points * 2)  # (n + g) * 2 by n * 2
    jac = s.limit_stencil.to_csr().toarray()
    full = np.kron(jac, np.eye(2)) @ ext  # d positions / d points, (N * 2, n * 2)
    rng = np.random.default_rng(0)
    cts = rng.normal(size=(3, s.n_vertices, 2))
    f = lambda p: s.evaluate(p)  # noqa: E731
    p0 = jnp.asarray(tagged.points)
    vjp = jax.jit(jax.vmap(lambda c: jax.vjp(f, p0)[1](c)[0]))
    out = np.asarray(vjp(jnp.asarray(cts)))
    want = (cts.reshape(3, -1) @ full).reshape(3, tagged.n_points, 2)
    np.testing.assert_allclose(out, want, atol=1e-10)
    no_tags = jnp.zeros(0)
    g = lambda p: evaluate_map(s.surface_map(), p, no_tags + 1, no_tags)  # noqa: E731
    (lt,) = jax.linear_transpose(g, p0)(jnp.asarray(cts[0]))  # (evaluate checks its input)
    np.testing.assert_allclose(np.asarray(lt), want[0], atol=1e-10)
    # and linearize: the JVP of the linear map at any point is the map
    _, lin = jax.linearize(f, p0 + 3.0)
    np.testing.assert_allclose(np.asarray(lin(p0)), np.asarray(f(p0)), atol=1e-10)


@pytest.mark.parametrize(
    "solver",
    [
        optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10),
        optx.GaussNewton(
            rtol=1e-10, atol=1e-10, linear_solver=lx.Normal(lx.CG(rtol=1e-12, atol=1e-12))
        ),
    ],
    ids=["lm-qr", "gn-normal-cg"],
)
def test_a_least_squares_fit_converges_to_the_dense_solution(tagged, solver):
    """optimistix materializes (LM's QR: a vmap of the JVP) or transposes (normal CG) the
    Jacobian of the residuals; both must reach the dense least-squares solution."""
    s = Surface(ControlMesh(tagged.points, tagged.triangles), levels=1)
    rng = np.random.default_rng(5)
    target = s.rest + rng.normal(0, 0.3, s.rest.shape)  # not reachable exactly
    p0 = jnp.asarray(tagged.points)

    def residuals(p, args):
        return (s.evaluate(p) - args).ravel()

    sol = optx.least_squares(residuals, solver, p0, args=jnp.asarray(target), max_steps=50)
    # The dense solution: positions are linear in the points, J p + c.
    jac = np.asarray(jax.jacfwd(lambda p: s.evaluate(p).ravel())(p0)).reshape(-1, p0.size)
    c = np.asarray(s.evaluate(p0)).ravel() - jac @ np.asarray(p0).ravel()
    best, *_ = np.linalg.lstsq(jac, target.ravel() - c, rcond=None)
    np.testing.assert_allclose(np.asarray(sol.value).ravel(), best, atol=1e-6)

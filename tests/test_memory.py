"""The memory budget (jaxtraj.memory): sizes, the budget context, the
liveness estimate against XLA's own figures, and the refusal message."""

import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtraj import build as B
from jaxtraj import memory as M
from jaxtraj import specs as S

G = 2**30


# ---------------------------------------------------------------------------
# sizes


@pytest.mark.parametrize("text, expected", [
    ("4G", 4 * G), ("4GB", 4 * G), ("4GiB", 4 * G), ("4gib", 4 * G), ("4 GiB", 4 * G), ("4Gi", 4 * G),
    ("512M", 512 * 2**20), ("512MB", 512 * 2**20), ("100k", 100 * 1024), ("100KiB", 100 * 1024),
    ("1.5G", 3 * 2**29), ("2T", 2 * 2**40), ("1000000", 1_000_000), ("1000000B", 1_000_000),
    ("1e9", 10**9), (" 64M ", 64 * 2**20), (".5K", 512), ("1.5", 1), (4096, 4096), (np.int64(7), 7),
    (1.5e9, 1_500_000_000),
])
def test_parse_size_good(text, expected):
    assert M.parse_size(text) == expected


@pytest.mark.parametrize("text", ["4X", "", "G", "-1G", "0", "0G", "0.0001", "1.2.3G", "4 G B", "four",
                                  "inf", "nan", "1e999", "1e999G", 0, -5, 0.5, float("inf"), True, None, [4], "4GiBs"])
def test_parse_size_bad(text):
    with pytest.raises(ValueError) as err:
        M.parse_size(text, name="--memory-budget")
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"--memory-budget = {text!r}: must be a size such as 512M, 4G or 1.5GiB")
    assert msg.endswith("> 0")


def test_parse_size_names_the_field():
    with pytest.raises(ValueError, match=r"^study\.memory = '4X': must be a size"):
        M.parse_size("4X", name="study.memory")
    assert str(pytest.raises(ValueError, M.parse_size, "4X").value) == (
        "--memory-budget = '4X': must be a size such as 512M, 4G or 1.5GiB "
        "(bytes, K, M, G, T, P; binary multiples), > 0")


@pytest.mark.parametrize("n, text", [
    (0, "0 B"), (900, "900 B"), (1023, "1023 B"), (1024, "1.00 KiB"), (12 * 1024, "12.0 KiB"),
    (512 * 2**20, "512 MiB"), (3 * 2**29, "1.50 GiB"), (100 * 2**40, "100 TiB"), (-2048, "-2.00 KiB"),
])
def test_format_bytes(n, text):
    assert M.format_bytes(n) == text


# ---------------------------------------------------------------------------
# what may be used, and the budget


def test_available_bytes_is_a_positive_int():
    n = M.available_bytes()
    assert isinstance(n, int) and n > 0


def test_meminfo_and_cgroup_files(tmp_path):
    (tmp_path / "meminfo").write_text("MemTotal: 100 kB\nMemFree: 10 kB\nMemAvailable:  2048 kB\n")
    assert M._meminfo_available(str(tmp_path / "meminfo")) == 2048 * 1024
    assert M._meminfo_available(str(tmp_path / "missing")) is None

    none = tmp_path / "self_cgroup"
    none.write_text("0::/\n")
    v2 = tmp_path / "v2"
    v2.mkdir()
    (v2 / "memory.max").write_text("max\n")
    (v2 / "memory.current").write_text("1000\n")
    assert M._cgroup_room(str(v2), str(none)) is None  # no limit
    (v2 / "memory.max").write_text("5000\n")
    (v2 / "memory.stat").write_text("anon 500\ninactive_file 300\n")
    assert M._cgroup_room(str(v2), str(none)) == 5000 - (1000 - 300)
    # a tighter limit on this process's own group below the mount
    (v2 / "job").mkdir()
    (v2 / "job" / "memory.max").write_text("2000\n")
    (v2 / "job" / "memory.current").write_text("1500\n")
    own = tmp_path / "own_cgroup"
    own.write_text("0::/job\n")
    assert M._cgroup_room(str(v2), str(own)) == 500

    v1 = tmp_path / "v1"
    (v1 / "memory").mkdir(parents=True)
    (v1 / "memory" / "memory.limit_in_bytes").write_text(f"{2**63 - 4096}\n")  # no limit
    (v1 / "memory" / "memory.usage_in_bytes").write_text("100\n")
    assert M._cgroup_room(str(v1), str(none)) is None
    (v1 / "memory" / "memory.limit_in_bytes").write_text("4000\n")
    assert M._cgroup_room(str(v1), str(none)) == 3900
    assert M._cgroup_room(str(tmp_path / "nothing"), str(tmp_path / "nothing")) is None


def test_default_budget_and_env(monkeypatch):
    monkeypatch.delenv(M.ENV_VAR, raising=False)
    assert M.DEFAULT_SHARE == 0.5
    assert abs(M.default_budget() - M.DEFAULT_SHARE * M.available_bytes()) < 0.05 * M.available_bytes()
    monkeypatch.setenv(M.ENV_VAR, "3G")
    assert M.default_budget() == M.budget() == 3 * G
    monkeypatch.setenv(M.ENV_VAR, "3X")
    with pytest.raises(ValueError, match=rf"^{M.ENV_VAR} = '3X': must be a size"):
        M.default_budget()


def test_use_nests_and_restores(monkeypatch):
    monkeypatch.setenv(M.ENV_VAR, "7G")
    assert M.budget() == 7 * G
    with M.use("2G") as b:
        assert b == M.budget() == 2 * G
        with M.use(1000) as inner:
            assert inner == M.budget() == 1000
        assert M.budget() == 2 * G
        with pytest.raises(RuntimeError):
            with M.use("1M"):
                raise RuntimeError("boom")
        assert M.budget() == 2 * G
    assert M.budget() == 7 * G
    with pytest.raises(ValueError, match="memory budget = '0': must be a size"):
        with M.use("0"):
            pass


# ---------------------------------------------------------------------------
# the estimate


def test_estimate_simple_exact():
    # a:f64[1000] (8000 B, live throughout); b = sin a (8000 B); c = mul b 2.0 (the
    # literal costs nothing): at the mul, a, b and c are live -> 3 * 8000 bytes
    x = jnp.ones(1000, jnp.float64)
    f = lambda x: jnp.sin(x) * 2  # noqa: E731
    assert M.estimate(f, x) == 24_000
    assert M.estimate(f, jax.ShapeDtypeStruct((1000,), jnp.float64)) == 24_000
    # wrapping in jit (a call) counts its outputs once, however deep
    assert M.estimate(jax.jit(f), x) == M.estimate(jax.jit(jax.jit(f)), x) == 24_000
    # freed after last use: a chain of 10 ops still peaks at 3 buffers
    g = lambda x: x + 1 + 2 + 3 + 4 + 5 + 6 + 7 + 8 + 9 + 10  # noqa: E731
    assert M.estimate(g, x) == 24_000
    # each buffer rounded up to the 64-byte alignment: f32[1000] is 4000 B -> 4032
    assert M.estimate(f, jnp.ones(1000, jnp.float32)) == 3 * 4032
    assert M.estimate(lambda s: s * 2, 1.0) == 128
    # the jaxpr walked directly; kwargs are traced as arguments
    assert M.estimate_jaxpr(jax.make_jaxpr(f)(x)) == 24_000
    assert M.estimate(lambda x, *, y: x + y, x, y=x) == 24_000


def test_estimate_no_deprecation_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        M.estimate(lambda x: jax.lax.cond(x[0] > 0, jnp.sin, jnp.cos, x), jnp.ones(10))


def _stacking_scan(n, width=100):
    def f(x):
        return jax.lax.scan(lambda c, _: (c + 1.0, jnp.sin(c)), x, None, length=n)
    return f, jax.ShapeDtypeStruct((width,), jnp.float64)


def test_scan_scales_linearly():
    e1 = M.estimate(*_stacking_scan(1000))
    e2 = M.estimate(*_stacking_scan(2000))
    assert 1.8 <= e2 / e1 <= 2.2
    assert e1 >= 1000 * 100 * 8  # the stacked output at least


def test_huge_problem_without_allocating():
    t0 = time.perf_counter()
    e = M.estimate(*_stacking_scan(10**10, width=1))
    assert time.perf_counter() - t0 < 10
    assert e > 80e9  # 10**10 float64 outputs


def _ratio(fn, *args):
    est = M.estimate(fn, *args)
    got = M.compiled_bytes(jax.jit(fn).lower(*args).compile())
    assert got is not None and got > 0
    return est / got


def test_estimate_bounds_compiled_scan():
    r = _ratio(*_stacking_scan(1000))
    assert 1.0 <= r <= 20, r
    # a scan over xs with a matrix carry, and a while loop
    xs = jax.ShapeDtypeStruct((50, 20, 20), jnp.float64)
    assert 1.0 <= _ratio(lambda xs: jax.lax.scan(lambda c, y: (c @ y, c), jnp.eye(20), xs), xs) <= 20
    a = jax.ShapeDtypeStruct((40, 40), jnp.float64)
    assert 1.0 <= _ratio(lambda a: jax.lax.fori_loop(0, 5, lambda i, c: jnp.sin(c) @ c, a), a) <= 20


def test_estimate_bounds_compiled_closed_loop_kernel():
    specs = S.make(move={"duration": 0.1}, loop={"settle": 0.05})  # 151 steps: compiles in about a second
    st = B.static_of(specs)
    kernel = B.kernel(st, B.Outputs(tracking=True))
    values = B.traced_values(specs, jnp.float64)
    fixed = {k: v for k, v in values.items() if k != "controller.kp"}
    rows = {"controller.kp": jax.ShapeDtypeStruct((8,), jnp.float64)}
    r = _ratio(jax.vmap(kernel, in_axes=(0, None)), rows, fixed)  # as jaxtraj.sweep compiles it
    assert 1.0 <= r <= 20, r


def test_estimate_bounds_a_descent_through_the_exact_peaks():
    """A vmapped descent on the exact peak acceleration, as the Adam and L-BFGS optima run one. While each
    coefficient's gradient was a pad into zeros the size of the profile's coefficients, XLA summed a profile's
    pads in one fused kernel that held them all at once, and its figure was 2.2x the estimate (ratio 0.46
    here; the Adam optimum's program 0.32): a chunk the budget accepted could use twice its share
    (docs/faults.md, case 150)."""
    from jaxtraj import profile as P

    def descent(x):
        def peak(x):
            return P.peaks(P.three_stage_split(2.0, 120.0, x[0], x[1], check=False)).acceleration

        return jax.lax.fori_loop(0, 3, lambda i, x: x - 1e-5 * jax.grad(peak)(x), x)

    assert 1.0 <= _ratio(jax.vmap(descent), jax.ShapeDtypeStruct((64, 2), jnp.float64)) <= 20


def test_lowering_scratch_is_counted():
    # scratch XLA allocates that the jaxpr does not show
    assert _ratio(lambda x: jnp.cumsum(x, axis=1), jax.ShapeDtypeStruct((8, 1000), jnp.float64)) >= 1.0
    assert _ratio(jnp.linalg.eigvals, jax.ShapeDtypeStruct((8, 3, 3), jnp.float64)) >= 1.0


def test_compiled_bytes_unavailable():
    class NoStats:
        def memory_analysis(self):
            return None

    class Broken:
        def memory_analysis(self):
            raise NotImplementedError

    assert M.compiled_bytes(NoStats()) is None
    assert M.compiled_bytes(Broken()) is None
    assert M.compiled_bytes(object()) is None


# ---------------------------------------------------------------------------
# what to do about it


def test_largest_fitting():
    assert M.largest_fitting(100, 50, 1050) == 10
    assert M.largest_fitting(100, 50, 1049) == 9
    assert M.largest_fitting(100, 2000, 1000) == 0
    with M.use(1000):
        assert M.largest_fitting(10, 0) == 100
    with pytest.raises(ValueError, match="per_item"):
        M.largest_fitting(0, 0, 100)


def test_check_fits(monkeypatch):
    monkeypatch.delenv(M.ENV_VAR, raising=False)
    M.check_fits(100, "sweep", budget_bytes=100)  # fits: nothing
    with pytest.raises(M.MemoryBudgetError) as err:
        M.check_fits(3 * G, "sweep of 10,000,000 rows", f"the largest that fits is {1_234_567:,} rows",
                     budget_bytes=2 * G)
    assert isinstance(err.value, ValueError)
    assert str(err.value) == (
        "sweep of 10,000,000 rows: needs an estimated 3.00 GiB, over the memory budget of 2.00 GiB "
        "(the budget given); the largest that fits is 1,234,567 rows")
    # the refusal names where the budget came from: it had always said "default 50% of the available memory"
    big = 2 * M.default_budget()
    with pytest.raises(M.MemoryBudgetError, match=r"\(--memory-budget, default 50% of the available memory\)$"):
        M.check_fits(big, "run")
    with M.use("1M"), pytest.raises(M.MemoryBudgetError) as err:
        M.check_fits(2 * 2**20, "run")
    assert str(err.value) == ("run: needs an estimated 2.00 MiB, over the memory budget of 1.00 MiB "
                              "(set by --memory-budget or memory.use)")
    monkeypatch.setenv(M.ENV_VAR, "1M")
    with pytest.raises(M.MemoryBudgetError) as err:
        M.check_fits(2 * 2**20, "run")
    assert str(err.value).endswith("(set by JAXTRAJ_MEMORY_BUDGET; --memory-budget overrides it)")
    # a study pins the budget it found for its run (memory.use): its refusal still names where that came from
    # (it had said "set by --memory-budget or memory.use" with no flag given)
    with M.use(M.budget(), M.budget_source()), pytest.raises(M.MemoryBudgetError) as err:
        M.check_fits(2 * 2**20, "run")
    assert str(err.value).endswith("(set by JAXTRAJ_MEMORY_BUDGET; --memory-budget overrides it)")


def test_module_imports_only_stdlib_numpy_jax():
    import ast
    import pathlib

    tree = ast.parse(pathlib.Path(M.__file__).read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert names <= {"__future__", "contextlib", "contextvars", "math", "os", "re", "typing", "numpy", "jax"}

"""The persistent compilation cache: on by default, a second process compiles nothing."""

import json
import os
import subprocess
import sys

import pytest
from conftest import fixture_path

# One inference in a fresh process; prints the cache hits/misses JAX recorded.
_RUN = r"""
import json, sys
import jax, numpy as np
events = {"hits": 0, "misses": 0}
def listen(name, **kw):
    if name == "/jax/compilation_cache/cache_hits":
        events["hits"] += 1
    elif name == "/jax/compilation_cache/cache_misses":
        events["misses"] += 1
jax.monitoring.register_event_listener(listen)
from unidepth_jax import UniDepthV1
kw = {} if sys.argv[2] == "default" else {"compile_cache": sys.argv[2]}
m = UniDepthV1.from_pretrained(sys.argv[1], **kw)
m.infer(np.zeros((30, 40, 3), np.uint8))
print("EVENTS", json.dumps(events))
"""


def _run(cache_arg: str, env_cache: str | None) -> dict:
    env = dict(os.environ)
    env.pop("UNIDEPTH_JAX_CACHE", None)
    if env_cache is not None:
        env["UNIDEPTH_JAX_CACHE"] = env_cache
    r = subprocess.run(
        [sys.executable, "-c", _RUN, str(fixture_path("tiny_a")), cache_arg],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("EVENTS"))
    return json.loads(line.split(" ", 1)[1])


@pytest.mark.slow
def test_second_process_loads_from_cache(tmp_path):
    cache = tmp_path / "xla"
    first = _run(str(cache), None)
    assert first["misses"] >= 1 and first["hits"] == 0
    assert any(cache.iterdir()), "nothing was written to the cache"
    assert len(list((cache / "param_shapes").glob("*.json"))) == 1  # kept for the next load
    second = _run(str(cache), None)
    assert second["misses"] == 0 and second["hits"] >= 1, second


@pytest.mark.slow
def test_environment_variable_and_off(tmp_path):
    via_env = tmp_path / "env_cache"
    assert _run("default", str(via_env))["misses"] >= 1
    assert any(via_env.iterdir())
    off = _run("off", str(tmp_path / "unused"))
    assert off["hits"] == 0 and off["misses"] == 0
    assert not (tmp_path / "unused").exists()


def test_explicit_choice_wins_over_later_defaults(tmp_path, monkeypatch):
    from unidepth_jax import compilation

    monkeypatch.setattr(compilation, "_explicit", [])
    monkeypatch.delenv("UNIDEPTH_JAX_CACHE", raising=False)
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        assert compilation.enable_cache("off") is None
        # A library call asking for "the default" after the user said off stays off.
        assert compilation.enable_cache(None) is None
        assert compilation.enable_cache(tmp_path / "c") == tmp_path / "c"
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
        assert compilation.enable_cache(None) == tmp_path / "c"
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_param_shapes_kept_beside_the_cache(tmp_path):
    """Loading traces the model's init once per config and model code; later processes read
    the shapes from the cache folder; an unreadable file is traced and rewritten."""
    import jax

    from unidepth_jax import checkpoints, keymap

    cfg, params = checkpoints.load(fixture_path("tiny_a"))
    want = {k: tuple(v.shape) for k, v in keymap.traverse_util.flatten_dict(params).items()}
    before = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        keymap._param_shapes.cache_clear()
        assert keymap.param_shapes(cfg) == want
        (path,) = (tmp_path / "param_shapes").glob("*.json")
        assert path == keymap._shapes_file(cfg)
        path.write_text(json.dumps([[["only"], [1]]]))  # what is on disk is what is read
        keymap._param_shapes.cache_clear()
        assert keymap.param_shapes(cfg) == {("only",): (1,)}
        path.write_text("{not json")
        keymap._param_shapes.cache_clear()
        assert keymap.param_shapes(cfg) == want
        assert json.loads(path.read_text())[0][0] == list(next(iter(want)))
        jax.config.update("jax_compilation_cache_dir", None)  # cache off: nothing on disk
        assert keymap._shapes_file(cfg) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        keymap._param_shapes.cache_clear()

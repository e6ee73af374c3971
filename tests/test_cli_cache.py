"""The CLI's persistent compilation cache: on by default for command-line runs, off with an empty setting."""

import os
import subprocess
import sys


def test_cache_folder_and_opt_out(tmp_path, monkeypatch):
    from jaxdrive import cli

    monkeypatch.setenv("JAXDRIVE_COMPILATION_CACHE", "")
    assert cli.enable_compilation_cache() is None
    code = ("import jax, jax.numpy as jnp; from jaxdrive import cli; p = cli.enable_compilation_cache(); "
            "jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready(); "
            "print(p, jax.config.jax_compilation_cache_dir)")
    env = {"JAXDRIVE_COMPILATION_CACHE": str(tmp_path / "xla"), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    p, configured = out.stdout.split()
    assert p == configured == str(tmp_path / "xla")
    assert (tmp_path / "xla").is_dir()


def _run(code, env):
    out = subprocess.run([sys.executable, "-c", code], env={"PATH": "/usr/bin:/bin", **env}, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_gym_constructors_turn_the_cache_on_even_after_earlier_compiles(tmp_path):
    code = ("import jax, jax.numpy as jnp; jax.jit(lambda x: x + 1)(1.0); "  # JAX already compiled something
            "import gymnasium, jaxdrive.gym; e = gymnasium.make('jaxdrive/Grid-v0'); e.reset(seed=0); e.step(0); "
            "print(jax.config.jax_compilation_cache_dir)")
    cache = tmp_path / "xla"
    (configured,) = _run(code, {"JAXDRIVE_COMPILATION_CACHE": str(cache),
                                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"})
    assert configured == str(cache)
    assert any(cache.iterdir())  # the env's compiled reset/step were written


def test_a_cache_the_user_configured_is_kept(tmp_path):
    from jaxdrive import cache

    code = ("import jax; from jaxdrive import cache; print(cache.enable_compilation_cache(), "
            "jax.config.jax_compilation_cache_dir)")
    mine = str(tmp_path / "mine")
    assert _run(code, {"JAX_COMPILATION_CACHE_DIR": mine, "JAXDRIVE_COMPILATION_CACHE": str(tmp_path / "x")}) == \
        [mine, mine]
    assert not (tmp_path / "x").exists()
    # the suite's own folder (conftest), shared with the commands its tests start
    assert cache.enable_compilation_cache() == os.environ["JAXDRIVE_COMPILATION_CACHE"]

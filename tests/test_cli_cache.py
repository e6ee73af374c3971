"""The CLI's persistent compilation cache: on by default for command-line runs, off with an empty setting."""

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
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    p, configured = out.stdout.split()
    assert p == configured == str(tmp_path / "xla")
    assert (tmp_path / "xla").is_dir()

"""The graph solvers recurse once per clique along the keyframe chain: isam2 on a large-stack thread
(fusion/estimators/big_stack.py) runs a log whose re-build pass overflowed the main thread's stack. A 24 h
log at 1 s keyframes overflowed the default 8 MB (exit 139); here the stack is cut to 128 KB, where 20
minutes already overflow it (measured: 8 minutes do not), so the test takes seconds."""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import textwrap

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STACK_BYTES = 128 * 1024

SCRIPT = textwrap.dedent("""
    import sys
    from fusion.simulate import simulate
    from fusion.estimators import isam2, config_from_profiles
    from fusion.sensors import get_gyro_profile, get_mag_profile
    meas = simulate("orbit", duration_s=1200.0, seed=3)
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0, frame="eci")
    fn = isam2.estimate_isam2 if sys.argv[1] == "entry" else isam2._estimate_isam2
    print("keyframes", len(fn(meas, config).t_ns))
""")


def _limited():
    resource.setrlimit(resource.RLIMIT_STACK, (STACK_BYTES, resource.getrlimit(resource.RLIMIT_STACK)[1]))


def _run(which: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", SCRIPT, which], cwd=REPO, capture_output=True, text=True,
                          preexec_fn=_limited, timeout=600)


@pytest.mark.skipif(not hasattr(resource, "RLIMIT_STACK"), reason="needs a settable stack limit (POSIX)")
def test_isam2_runs_a_log_whose_solve_overflows_the_main_threads_stack():
    bare = _run("bare")                   # the solver in the main thread: the control, it must overflow
    assert bare.returncode != 0, "the 128 KB stack no longer overflows: the test lost its purpose"
    ok = _run("entry")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "keyframes 1201" in ok.stdout

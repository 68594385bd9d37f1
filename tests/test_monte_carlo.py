"""icjax.monte_carlo: per-run summaries equal regenerated runs, and do not depend on the chunk
size, the device count or the process count; checkpoints resume after kill -9, verify their
chunks and recompute damaged ones; bad input; studies around a nonlinear plant (the Crazyflie
cascade with one controller per axis)."""

import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import icjax
from axes import axis_controllers
from icjax import quadrotor
from icjax._monte_carlo import CheckpointWarning, _Checkpoint

P = icjax.paper_problem()
RUNS = 600


@pytest.fixture(scope="module")
def safe_ic():
    return icjax.design_ic(P, safe=True)


@pytest.fixture(scope="module")
def family(safe_ic):
    return icjax.references.paper_family(safe_ic.domain, N=60)


#: the module's costly fixtures (study, crazyflie_study) are built once, on one worker
pytestmark = pytest.mark.xdist_group("monte_carlo")


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return tmp_path_factory.mktemp("pristine") / "ck"


@pytest.fixture(scope="module")
def study(safe_ic, family, pristine):
    """The 600-run study, written to a checkpoint as it goes (`checkpointed`, kept pristine)."""
    res = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=pristine, progress=False)
    assert res.resumed_chunks == 0
    return res


def as_array(result):
    return np.stack([np.asarray(a, float) for a in result.summary])


@pytest.mark.slow
def test_summaries_equal_regenerated_runs(safe_ic, family, study):
    """Run i is family(fold_in(key, i)): re-simulated alone it gives the study's numbers."""
    k = jax.random.key(7)
    for i in (0, 1, 255, 256, RUNS - 1):
        x0, r = family(jax.random.fold_in(k, i))
        tr = icjax.simulate(safe_ic, x0, r)
        J = float(icjax.tracking_cost(tr.x, tr.u, r, P.Q, P.R))
        assert float(study.summary.cost[i]) == pytest.approx(J, rel=1e-12)
        s = icjax.summarize(tr, r, P)
        for field in ("saturated", "infeasible", "filtered", "empty"):
            assert int(getattr(study.summary, field)[i]) == int(getattr(s, field))
        np.testing.assert_allclose(study.summary.final_error[i], np.linalg.norm(tr.x[-1] - r[-1]), rtol=1e-10)
        assert float(study.summary.violation_x[i]) == float(s.violation_x) == 0.0
    assert study.summary.cost.shape == (RUNS,) and study.table()["runs"] == RUNS
    assert study.table()["runs with filtered steps"] > 0  # the filter acted on these runs


@pytest.mark.slow
def test_the_published_ic_violates_on_the_same_runs(family, study):
    """Not vacuous: the unsafe IC on the same keys leaves X on some runs, the safe one never."""
    unsafe = icjax.monte_carlo(icjax.design_ic(P), family, RUNS, key=7, chunk=256, progress=False)
    assert unsafe.table()["runs violating X or U"] > 0 and unsafe.table()["runs with infeasible steps"] > 0
    assert study.table()["runs violating X or U"] == 0 and study.table()["runs with empty S(x)"] == 0


@pytest.mark.slow
def test_identical_for_two_chunk_sizes(safe_ic, family, study):
    other = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=1024, progress=False)
    np.testing.assert_array_equal(as_array(other), as_array(study))


@pytest.mark.slow
def test_a_user_family_and_a_user_statistic(safe_ic):
    """A family written by the user (steps from random starts inside a box), and a per-run
    statistic computed in the loop from the trajectory."""

    def family(key):
        a, b = jax.random.split(key)
        level = jax.random.uniform(a, (), minval=-3.0, maxval=3.0)
        r = jnp.stack([jnp.full(41, level), jnp.zeros(41)], axis=1)
        return jax.random.uniform(b, (2,), minval=-0.5, maxval=0.5), r

    stats = {"max_u": lambda tr, r: jnp.max(jnp.abs(tr.u)), "last_x": lambda tr, r: tr.x[-1]}
    res = icjax.monte_carlo(safe_ic, family, 300, key=1, chunk=256, summaries=stats, progress=False)
    assert res.extra["max_u"].shape == (300,) and res.extra["last_x"].shape == (300, 2)
    x0, r = family(jax.random.fold_in(jax.random.key(1), 123))
    tr = icjax.simulate(safe_ic, x0, r)
    np.testing.assert_allclose(res.extra["max_u"][123], np.max(np.abs(tr.u)), rtol=1e-12)
    np.testing.assert_allclose(res.extra["last_x"][123], tr.x[-1], rtol=1e-10, atol=1e-12)
    # without the hook the summaries are the same numbers
    plain = icjax.monte_carlo(safe_ic, family, 300, key=1, chunk=256, progress=False)
    np.testing.assert_array_equal(as_array(plain), as_array(res))


@pytest.mark.slow
def test_mpc_joins_on_the_same_runs(family, study):
    mpc = icjax.MPC(P, horizon=60)
    res = icjax.monte_carlo(mpc, family, 5, key=7, progress=False)
    k = jax.random.key(7)
    x0, r = family(jax.random.fold_in(k, 3))
    tr = mpc.simulate(np.asarray(x0), np.asarray(r))
    assert float(res.summary.cost[3]) == pytest.approx(float(icjax.summarize(tr, r, P).cost), rel=1e-9)
    assert np.all(res.summary.cost <= np.asarray(study.summary.cost[:5]) * (1 + 1e-9))  # MPC is the optimum


@pytest.mark.slow
def test_bad_input(safe_ic, family, tmp_path):
    with pytest.raises(ValueError, match="runs must be an integer >= 1"):
        icjax.monte_carlo(safe_ic, family, 0)
    with pytest.raises(ValueError, match=r"x0 of shape \(2,\) and a reference"):
        icjax.monte_carlo(safe_ic, lambda k: (jnp.zeros(3), jnp.zeros((5, 2))), 10)
    with pytest.raises(ValueError, match=r"x0 of shape \(2,\) and a reference"):
        icjax.monte_carlo(safe_ic, lambda k: (jnp.zeros(2), jnp.zeros(5)), 10)

    def sometimes_nan(key):
        x0, r = family(key)
        return x0, jnp.where(jax.random.uniform(key) < 0.05, jnp.nan, r)  # about 1 run in 20

    with pytest.raises(ValueError, match="NaN or inf .* of run") as err:
        icjax.monte_carlo(safe_ic, sometimes_nan, 600, chunk=256, progress=False)
    i = int(str(err.value).split("of run ")[1].split()[0])
    assert not np.all(np.isfinite(sometimes_nan(jax.random.fold_in(jax.random.key(0), i))[1]))
    icjax.monte_carlo(safe_ic, family, 300, key=1, chunk=256, checkpoint=tmp_path / "ck", progress=False)
    with pytest.raises(ValueError, match="belongs to another study .*key"):
        icjax.monte_carlo(safe_ic, family, 300, key=2, chunk=256, checkpoint=tmp_path / "ck", progress=False)
    with pytest.raises(ValueError, match="belongs to another study .*controller"):
        icjax.monte_carlo(icjax.design_ic(P), family, 300, key=1, chunk=256, checkpoint=tmp_path / "ck", progress=False)


# ---------------------------------------------------------------------------- verified checkpoints
@pytest.fixture(scope="module")
def checkpointed(study, pristine):
    """The checkpoint of ``study`` (3 chunks), kept pristine: tests damage copies."""
    return pristine


def assert_same_summaries(result, study):
    for field in icjax.RunSummary._fields:
        np.testing.assert_array_equal(getattr(result.summary, field), getattr(study.summary, field), err_msg=field)


def _manifest(ck):
    return json.loads((ck / "manifest.json").read_text())


def _truncate(f, ck):
    f.write_bytes(f.read_bytes()[:1000])


def _flip_bytes(f, ck):
    data = bytearray(f.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 8] = bytes(b ^ 0xFF for b in data[len(data) // 2 : len(data) // 2 + 8])
    f.write_bytes(bytes(data))


def _rewrite_numbers(f, ck):
    """A valid npz of the same arrays, one cost changed: only the checksum can tell."""
    with np.load(f) as z:
        flat = {k: z[k] for k in z.files}
    flat["summary.cost"] = flat["summary.cost"].copy()
    flat["summary.cost"][5] += 1.0
    size = f.stat().st_size
    with open(f, "wb") as out:
        np.savez(out, **flat)
    assert f.stat().st_size == size  # the same size: not a truncation


def _drop_checksum(f, ck):
    manifest = _manifest(ck)
    del manifest["chunks"][f.name]
    (ck / "manifest.json").write_text(json.dumps(manifest))


def _garbage_with_its_checksum(f, ck):
    """Not a zip, and recorded as such: the checksum holds, parsing fails."""
    import hashlib

    f.write_bytes(b"not a zip file")
    manifest = _manifest(ck)
    manifest["chunks"][f.name] = {"bytes": 14, "sha256": hashlib.sha256(b"not a zip file").hexdigest()}
    (ck / "manifest.json").write_text(json.dumps(manifest))


def _written_before_non_finite(f, ck):
    """A chunk as icjax wrote it before RunSummary counted non-finite steps, its checksum on record."""
    import hashlib

    with np.load(f) as z:
        flat = {k: z[k] for k in z.files if k != "summary.non_finite"}
    buffer = io.BytesIO()
    np.savez(buffer, **flat)
    f.write_bytes(buffer.getvalue())
    manifest = _manifest(ck)
    manifest["chunks"][f.name] = {"bytes": f.stat().st_size, "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}
    (ck / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.slow
@pytest.mark.parametrize(
    "damage,problem",
    [
        (_truncate, r"truncated \(1000 of \d+ bytes\)"),
        (_flip_bytes, r"altered \(sha256"),
        (_rewrite_numbers, r"altered \(sha256"),
        (_drop_checksum, "no checksum recorded"),
        (_garbage_with_its_checksum, r"unreadable \("),
        (_written_before_non_finite, "written by an icjax that did not count non-finite steps"),
    ],
    ids=["truncated", "flipped-bytes", "rewritten-numbers", "no-checksum", "unreadable", "before-non-finite"],
)
def test_a_damaged_chunk_is_named_and_recomputed(safe_ic, family, study, checkpointed, tmp_path, damage, problem):
    ck = tmp_path / "ck"
    shutil.copytree(checkpointed, ck)
    damage(ck / "chunk_000001.npz", ck)
    with pytest.warns(CheckpointWarning, match=r"chunk_000001\.npz: " + problem):
        resumed = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=ck, progress=False)
    assert resumed.resumed_chunks == 2  # chunks 0 and 2 loaded, 1 recomputed
    assert_same_summaries(resumed, study)
    # the recomputed chunk is the original file again, and its checksum is on record
    assert (ck / "chunk_000001.npz").read_bytes() == (checkpointed / "chunk_000001.npz").read_bytes()
    assert _manifest(ck)["chunks"] == _manifest(checkpointed)["chunks"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        again = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=ck, progress=False)
    assert again.resumed_chunks == 3
    assert_same_summaries(again, study)


@pytest.mark.slow
def test_a_chunk_whose_file_is_missing_is_computed_silently(safe_ic, family, study, checkpointed, tmp_path):
    """A recorded checksum without its file is a kill between the two writes: no warning."""
    ck = tmp_path / "ck"
    shutil.copytree(checkpointed, ck)
    (ck / "chunk_000002.npz").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        resumed = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=ck, progress=False)
    assert resumed.resumed_chunks == 2
    assert_same_summaries(resumed, study)


@pytest.mark.slow
def test_an_old_format_checkpoint_is_refused(safe_ic, family, checkpointed, tmp_path):
    ck = tmp_path / "ck"
    shutil.copytree(checkpointed, ck)
    old = dict(_manifest(ck)["study"], format=1)  # format 1: the fingerprint alone, no checksums
    (ck / "manifest.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="has format 1, this icjax reads format 2"):
        icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=ck, progress=False)
    (ck / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json is unreadable"):
        icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=256, checkpoint=ck, progress=False)


def test_concurrent_manifest_writers_lose_no_entry(tmp_path):
    """Two writers of one checkpoint (as two processes are) each record their own chunks at
    the same time: every entry of both ends in the manifest."""
    fingerprint = {"runs": 1}
    writers = [_Checkpoint(tmp_path, fingerprint) for _ in range(3)]
    names = [[f"chunk_{w}{i:05d}.npz" for i in range(40)] for w in range(2)]

    def record(w):
        for name in names[w]:
            writers[w]._record({name: {"bytes": 1, "sha256": name}})

    threads = [threading.Thread(target=record, args=(w,)) for w in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(_manifest(tmp_path)["chunks"]) == sorted(names[0] + names[1])
    # a writer that read the manifest before those entries existed merges them in, not over
    writers[2]._record({"chunk_late.npz": {"bytes": 1, "sha256": "x"}})
    assert sorted(_manifest(tmp_path)["chunks"]) == sorted(names[0] + names[1] + ["chunk_late.npz"])


@pytest.mark.parametrize("chunk", [0, -256, 2.5, True, "256", float("nan")])
def test_bad_chunk_sizes(safe_ic, family, chunk):
    with pytest.raises(ValueError, match="chunk must be an integer >= 1"):
        icjax.monte_carlo(safe_ic, family, 10, chunk=chunk, progress=False)


def _run_python(code, env=None, timeout=600):
    env = dict(os.environ, JAX_PLATFORMS="cpu", **(env or {}))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


STUDY = """
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np, icjax
ctrl = icjax.design_ic(icjax.paper_problem(), safe=True)
family = icjax.references.paper_family(ctrl.domain, N=60)
"""


@pytest.mark.slow
def test_resume_after_kill_9_gives_the_identical_result(safe_ic, family, tmp_path):
    ck = tmp_path / "ck"
    runs = 256 * 24
    proc = _run_python(
        STUDY + f"icjax.monte_carlo(ctrl, family, {runs}, key=5, chunk=256, checkpoint={str(ck)!r}, progress=False)"
    )
    deadline = time.time() + 300
    while time.time() < deadline and len(list(ck.glob("chunk_*.npz"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # at whatever moment it is
    proc.wait()
    finished = sorted(ck.glob("chunk_*.npz"))
    assert 3 <= len(finished) < 24, len(finished)
    stamps = {f: f.stat().st_mtime_ns for f in finished}
    resumed = icjax.monte_carlo(safe_ic, family, runs, key=5, chunk=256, checkpoint=ck, progress=False)
    assert resumed.resumed_chunks == len(finished)
    assert all(f.stat().st_mtime_ns == t for f, t in stamps.items())  # not recomputed, not rewritten
    fresh = icjax.monte_carlo(safe_ic, family, runs, key=5, chunk=256, progress=False)
    np.testing.assert_array_equal(as_array(resumed), as_array(fresh))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_identical_on_two_processes(safe_ic, family, study, tmp_path):
    """Two processes on localhost with JAX's own runtime (gloo CPU collectives): each gets the
    full result, equal to the single-process one. Both write one checkpoint: its manifest
    records every chunk, and this process resumes all of them without a warning."""
    port = _free_port()
    ck = tmp_path / "ck"
    code = (
        """
import sys, jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize("127.0.0.1:{port}", num_processes=2, process_id={pid})
"""
        + STUDY
        + """
assert jax.process_count() == 2 and len(jax.devices()) == 2
res = icjax.monte_carlo(ctrl, family, {runs}, key=7, chunk=256, checkpoint={ck!r}, progress=False)
np.save({out!r}, np.stack([np.asarray(a, float) for a in res.summary]))
"""
    )
    procs = [_run_python(code.format(port=port, pid=i, runs=RUNS, ck=str(ck), out=str(tmp_path / f"p{i}.npy"))) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    for i in range(2):
        np.testing.assert_array_equal(np.load(tmp_path / f"p{i}.npy"), as_array(study))
    assert sorted(_manifest(ck)["chunks"]) == ["chunk_000000.npz", "chunk_000001.npz"]  # 2 chunks of 512
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        resumed = icjax.monte_carlo(safe_ic, family, RUNS, key=7, chunk=512, checkpoint=ck, progress=False)
    assert resumed.resumed_chunks == 2
    assert_same_summaries(resumed, study)


# ---------------------------------------------------------------------------- around a plant
PLANT_RUNS = 300
CRAZYFLIE = """
from icjax import quadrotor as q
lateral, vertical = q.axis_problems(N=50)
Q, R = q.AXIS_WEIGHTS
ctrl = icjax.decoupled([icjax.design_ic(lateral, low=(Q, 10 * R)), icjax.design_lqr(vertical, low=(Q, 10 * R), safe=True)])
family = icjax.references.waypoint_family(M=60, x0="plant", gusts=True)
plant = q.cascade_plant()
"""


@pytest.fixture(scope="module")
def crazyflie():
    """One controller per axis (IC lateral, safe LQR vertical) around the 7-state cascade, from
    hover at the first waypoint, with gusts w (M, 2): the study of CRAZYFLIE."""
    axes = axis_controllers()
    ctrl = icjax.decoupled([axes["lateral-ic"], axes["vertical-lqr-safe"]])
    return ctrl, icjax.references.waypoint_family(M=60, x0="plant", gusts=True), quadrotor.cascade_plant()


def max_roll(tr, r):
    return jnp.max(jnp.abs(tr.plant_x[:, 2]))


@pytest.fixture(scope="module")
def crazyflie_study(crazyflie):
    ctrl, family, plant = crazyflie
    return icjax.monte_carlo(
        ctrl,
        family,
        PLANT_RUNS,
        key=3,
        chunk=256,
        progress=False,
        plant=plant,
        output=quadrotor.output,
        summaries={"max_roll": max_roll},
    )


@pytest.mark.slow
def test_a_plant_study_equals_regenerated_runs(crazyflie, crazyflie_study):
    """Run i re-simulated alone around the plant gives the study's numbers; the summaries are
    those of the outputs (summarize on Trajectory.x), the user's statistic sees plant_x."""
    ctrl, family, plant = crazyflie
    k = jax.random.key(3)
    for i in (0, 1, 255, 256, PLANT_RUNS - 1):
        x0, r, w = family(jax.random.fold_in(k, i))
        tr = icjax.simulate(ctrl, x0, r, w=w, plant=plant, output=quadrotor.output)
        s = icjax.summarize(tr, r, ctrl)
        assert float(crazyflie_study.summary.cost[i]) == pytest.approx(float(s.cost), rel=1e-12)
        for field in ("saturated", "infeasible", "filtered", "empty"):
            assert int(getattr(crazyflie_study.summary, field)[i]) == int(getattr(s, field)), field
        np.testing.assert_allclose(crazyflie_study.summary.final_error[i], float(s.final_error), rtol=1e-10)
        np.testing.assert_allclose(crazyflie_study.summary.violation_x[i], float(s.violation_x), rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(crazyflie_study.extra["max_roll"][i], float(max_roll(tr, r)), rtol=1e-12)
    assert crazyflie_study.table()["runs with saturated steps"] > 0 and np.all(crazyflie_study.extra["max_roll"] > 1e-3)


@pytest.mark.slow
def test_a_plant_study_does_not_depend_on_the_chunk_size(crazyflie, crazyflie_study):
    ctrl, family, plant = crazyflie
    other = icjax.monte_carlo(ctrl, family, PLANT_RUNS, key=3, chunk=512, progress=False, plant=plant, output=quadrotor.output)
    np.testing.assert_array_equal(as_array(other), as_array(crazyflie_study))


@pytest.mark.slow
def test_a_plant_study_checkpoint_fingerprints_the_plant(crazyflie, tmp_path):
    """Resumed with an equal plant (a new function object of the same model), refused with
    another model (the PD roll loop)."""
    ctrl, family, plant = crazyflie
    ck = tmp_path / "ck"

    def run(plant):
        return icjax.monte_carlo(
            ctrl, family, 256, key=3, chunk=256, checkpoint=ck, progress=False, plant=plant, output=quadrotor.output
        )

    first = run(plant)
    again = run(quadrotor.cascade_plant())
    assert again.resumed_chunks == 1
    np.testing.assert_array_equal(as_array(again), as_array(first))
    with pytest.raises(ValueError, match="belongs to another study .*plant"):
        run(quadrotor.cascade_plant(attitude="pd"))


@pytest.mark.slow
def test_a_family_is_checked_against_the_plant(crazyflie):
    ctrl, family, plant = crazyflie
    on_output = icjax.references.waypoint_family(M=60)  # x0 in the controller's coordinates (4,)
    with pytest.raises(ValueError, match=r"plant\(x, u, w\) failed for x of shape \(4,\) \(the family's x0\)"):
        icjax.monte_carlo(ctrl, on_output, 10, plant=plant, output=quadrotor.output, progress=False)
    with pytest.raises(ValueError, match=r"output\(x\) must return the controller's state, shape \(4,\)"):
        icjax.monte_carlo(ctrl, family, 10, plant=plant, output=lambda x: x[:3], progress=False)
    short_w = lambda key: family(key)[:2] + (jnp.zeros((59, 2)),)
    with pytest.raises(ValueError, match=r"family\(key\) must return x0 \(the plant's state\), a reference \(M\+1, 4\)"):
        icjax.monte_carlo(ctrl, short_w, 10, plant=plant, output=quadrotor.output, progress=False)
    with pytest.raises(ValueError, match="output= needs plant="):
        icjax.monte_carlo(ctrl, on_output, 10, output=quadrotor.output, progress=False)
    # without a plant, a plant-state family is refused as before
    with pytest.raises(ValueError, match=r"x0 of shape \(4,\) and a reference"):
        icjax.monte_carlo(ctrl, family, 10, progress=False)


@pytest.mark.slow
def test_a_plant_study_is_identical_on_two_devices(crazyflie_study, tmp_path):
    """The CRAZYFLIE study on two host devices of one process equals the single-device one (the
    runs sharded over the devices; over two processes, test_identical_on_two_processes)."""
    code = (
        """
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np, icjax
assert len(jax.devices()) == 2
"""
        + CRAZYFLIE
        + f"""
res = icjax.monte_carlo(ctrl, family, {PLANT_RUNS}, key=3, chunk=256, progress=False, plant=plant, output=q.output)
np.save({str(tmp_path / "devices.npy")!r}, np.stack([np.asarray(a, float) for a in res.summary]))
"""
    )
    devices = _run_python(code, env={"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    _, err = devices.communicate(timeout=600)
    assert devices.returncode == 0, err[-3000:]
    np.testing.assert_array_equal(np.load(tmp_path / "devices.npy"), as_array(crazyflie_study))

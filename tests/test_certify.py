"""The certificate on Dask (issue 19, item 3: "run on Dask like sweep"): the same certificate as in one process.

The oracle is an exact replay: the serial certificate (``workers=0``, every arm one after the other in this
process, the path the rest of tests/test_robust.py checks against direct verdicts) — on a two-worker local
cluster the same arms must come back in the same order, with the same verdicts, the same outward search and
the same numbers to round-off.  The cluster is started from an environment without the suite's BLAS setting,
as a user's shell is (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re

import pytest
from numpy.testing import assert_allclose

import flexctrl as fc
from flexctrl.certify import certify_scheduled, check_arm, check_engine
from flexctrl.cli import main
from flexctrl.errors import RequestError
from conftest import cluster_from_user_env

ELEMENTS = 16
ZETA = 1e-3
#: Tip mass x modulus, 3 x 2 arms: the quiet LQG loses stability inside it (so verdicts of both kinds are compared).
BOX = {"arm.tip_mass": (0.0, 0.3), "arm.youngs_modulus": (1.8e11, 2.2e11)}

#: Round-off between two processes' BLAS (both one thread; in practice bit-equal).
RTOL = 1e-9


@pytest.fixture(scope="module")
def arm():
    return dataclasses.replace(fc.load_arm(fc.bundled_model()), elements=ELEMENTS)


@pytest.fixture(scope="module")
def spec(arm):
    # the wave-2 bundled quiet LQG, unscheduled (tests/test_robust.py's fragile design) on 16 elements, a 2 s move
    return dataclasses.replace(arm.controls["lqg"], verify_elements=ELEMENTS, t_end=2.0, process_noise=1e-3, schedule=None,
                               roll_off={"frequency": 100.0, "order": 2},
                               weights={"tip_position": 100.0, "modal_energy": 10.0, "torque": 1.0})


@pytest.fixture(scope="module")
def design(arm, spec):
    fe = fc.assemble(arm)
    return fc.design_controller(fe, spec, fc.modal_analysis(fe, method="dense"))


@pytest.fixture(scope="module")
def cluster():
    with cluster_from_user_env(2) as c:
        yield c


def assert_same_arms(got, expected):
    assert [dict(a.values) for a in got] == [dict(a.values) for a in expected]
    for a, b in zip(got, expected):
        for f in dataclasses.fields(a):
            u, v = getattr(a, f.name), getattr(b, f.name)
            if isinstance(v, float):
                assert_allclose(u, v, rtol=RTOL, atol=0, equal_nan=True, err_msg=f"{dict(b.values)} {f.name}")
            elif f.name != "values":
                assert u == v, (dict(b.values), f.name)


@pytest.fixture(scope="module")
def serial(arm, design, spec):
    return fc.certify(arm, design, BOX, grid=(3, 2), damping=ZETA, spec=spec, reach=0.5, workers=0)


def test_the_certificate_on_two_workers_is_the_serial_one(arm, design, spec, serial, cluster):
    cert = fc.certify(arm, design, BOX, grid=(3, 2), damping=ZETA, spec=spec, reach=0.5,
                      scheduler=cluster.scheduler_address)
    assert cert.workers == 2 and serial.workers == 0
    assert cert.n_arms == serial.n_arms == 6
    # the box straddles the loss, and the search finds where it is lost: otherwise the comparison is void
    assert 0 < serial.stable_fraction < 1
    assert any(v is not None for side in serial.holds_to.values() for v in side)
    assert_same_arms(cert.arms, serial.arms)
    assert dict(cert.worst.values) == dict(serial.worst.values)
    assert_allclose(cert.worst_damping_margin, serial.worst_damping_margin, rtol=RTOL)
    assert dict(cert.holds_to) == dict(serial.holds_to)  # bisection on the same verdicts: the same floats
    assert dict(cert.search_step) == dict(serial.search_step) and dict(cert.search_tol) == dict(serial.search_tol)
    s, c = serial.summary(), cert.summary()
    assert {k: v for k, v in c.items() if k not in ("wall_time_s", "workers")} == \
        {k: v for k, v in s.items() if k not in ("wall_time_s", "workers")}


def test_arms_with_their_own_designs_on_the_cluster_are_check_arm_each(arm, spec, design, cluster):
    # a schedule's case (certify_scheduled): a different design per arm, each arm's own check; 17 arms in
    # batches of 3 on 2 workers, the switch at the midpoint 0.15 kg (the 9th arm, the heavier design there), so
    # the batch of arms 7-9 ships both designs
    fe = fc.assemble(dataclasses.replace(arm, tip_mass=0.3))
    heavy = fc.design_controller(fe, spec, fc.modal_analysis(fe, method="dense"))
    flags = {"redesign": False, "bangbang": False, "margins": True}
    cert = certify_scheduled(arm, spec, (0.0, 0.3), (design, heavy), {"arm.tip_mass": (0.0, 0.3)}, grid=(17,),
                             damping=ZETA, reach=0.5, scheduler=cluster.scheduler_address, **flags)
    assert cert.workers == 2
    nominal = dataclasses.replace(arm, elements=ELEMENTS)
    expected = [check_arm(design if a.values["arm.tip_mass"] < 0.15 else heavy, nominal, a.values, ZETA, **flags)
                for a in cert.arms]
    assert_same_arms(cert.arms, expected)
    # the two designs differ on the same arm (else a design mix-up could not show)
    both = [check_arm(d, nominal, {"arm.tip_mass": 0.15}, ZETA, **flags).max_abs_z for d in (design, heavy)]
    assert not math.isclose(*both, rel_tol=1e-6)


def test_a_scheduled_certificate_runs_on_the_cluster_it_is_given(arm, spec, cluster):
    # control --certify reaches the certificate through robust.certify_design, with a schedule through
    # certify_schedule: the cluster's certificate equals the one judged in this process, arm for arm
    from flexctrl.robust import certify_design

    scheduled = dataclasses.replace(spec, schedule=(0.0, 0.3))
    box, options = {"arm.tip_mass": (0.0, 0.3)}, dict(grid=(3,), damping=ZETA)
    there = certify_design(arm, scheduled, box, scheduler=cluster.scheduler_address, **options)
    here = certify_design(arm, scheduled, box, workers=0, **options)
    assert (there.workers, here.workers) == (2, 0)
    assert_same_arms(there.arms, here.arms)
    with pytest.raises(RequestError, match=r"^workers = -1"):  # checked before the schedule is designed
        certify_design(arm, scheduled, box, workers=-1, **options)


@pytest.mark.parametrize("workers, scheduler, match", [
    (-1, None, r"^workers = -1: expected a whole number of local worker processes >= 1"),
    (10_000, None, r"^workers = 10000: expected .* \(4 per core on this machine\)"),
    (1.5, None, r"^workers = 1\.5"),
    (True, None, r"^workers = True"),
    (2, "tcp://127.0.0.1:8786", r"^workers: caps the local cluster only; expected no workers with a scheduler"),
    (None, "http://127.0.0.1:8786", r"^--scheduler 'http://127\.0\.0\.1:8786': scheme 'http'"),
    (None, "127.0.0.1", r"^--scheduler '127\.0\.0\.1': no PORT"),
])
def test_bad_workers_and_schedulers_are_refused_before_anything_runs(arm, spec, workers, scheduler, match):
    with pytest.raises(RequestError, match=match):
        check_engine(workers, scheduler)
    # certify checks them first: a spec would be designed, a cluster started, before a later refusal
    with pytest.raises(RequestError, match=match):
        fc.certify(arm, spec, {"arm.tip_mass": (-1.0, 0.0)}, workers=workers, scheduler=scheduler)


# -- the command line ------------------------------------------------------------------

def _control(capsys, *extra):
    # one key (13 arms: the command line's default grid), 8 elements: the command's wiring, kept cheap
    # the unscheduled robust LQG (a scheduled spec's certificate: test_a_scheduled_certificate_runs_on_the_cluster_it_is_given)
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--spec", "lqg_robust", "--elements", "8",
                 "--t-end", "2", "--certify", "--robust", "arm.tip_mass=0:0.3", "--json", *extra])
    out, err = capsys.readouterr()
    return code, out, err


def test_control_certify_on_a_scheduler_gives_the_serial_certificate(capsys, cluster):
    code, out, _ = _control(capsys, "--scheduler", cluster.scheduler_address)
    got = json.loads(out)["certificate"]
    # the same certificate made here in this process, as control makes it (its design, the declared damping)
    arm = fc.load_arm(fc.bundled_model(), elements=8)
    spec = dataclasses.replace(arm.controls["lqg_robust"], t_end=2.0, verify_elements=None)
    serial = fc.certify(arm, spec, {"arm.tip_mass": (0.0, 0.3)}, damping=spec.verify_damping, workers=0).summary()
    assert got["workers"] == 2 and serial["workers"] == 0 and got["n_arms"] == 13 and got["schedule"] is serial["schedule"] is None
    assert code == (0 if serial["stable_fraction"] == 1 else 1)
    for c in (got, serial):
        del c["wall_time_s"], c["workers"]
    assert got == serial


@pytest.mark.parametrize("extra, match", [
    (["--workers", "-2"], r"--workers: '-2': expected a whole number >= 0"),
    (["--workers", "999"], r"--workers = 999: expected a whole number of local worker processes >= 1"),
    (["--scheduler", "http://x:1"], r"--scheduler 'http://x:1': scheme 'http'"),
    (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2"], r"--workers: caps the local cluster only"),
])
def test_control_refuses_bad_cluster_options_in_one_line(capsys, extra, match):
    code, out, err = _control(capsys, *extra)
    assert code == 2 and err.count("\n") == 1 and not out, err
    assert re.search(match, err), err


def test_cluster_options_without_certify_are_refused(capsys):
    code = main(["control", str(fc.bundled_model()), "--design", "lqg", "--workers", "2"])
    err = capsys.readouterr().err
    assert code == 2 and "--workers: runs the certificate's arms: expected --certify" in err, err

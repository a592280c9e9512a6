"""Every site-validation error names its field in one line; shipped sites are valid."""

from __future__ import annotations

import copy
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml

from onboard.contract.site import SHIPPED, load_site, parse_site, shipped_site_path
from onboard.errors import SiteError

REPO = Path(__file__).resolve().parents[2]


def default_data() -> dict:
    return yaml.safe_load(shipped_site_path("default").read_text())


def mutate(path: str, value: object) -> dict:
    data = copy.deepcopy(default_data())
    keys = path.split("/")
    target = data
    for k in keys[:-1]:
        target = target[int(k)] if isinstance(target, list) else target[k]
    last = keys[-1]
    if value is DELETE:
        del target[int(last) if isinstance(target, list) else last]
    elif isinstance(target, list):
        target[int(last)] = value
    else:
        target[last] = value
    return data


DELETE = object()

CASES = [
    ("edges/2/to", "X", "edges[2].to: unknown node 'X'"),
    ("edges/0/from", "NOPE", "edges[0].from: unknown node"),
    ("edges/1/length", -3, "edges[1].length: must be an integer >= 1"),
    ("edges/1/length", 0, "edges[1].length"),
    ("edges/1/length", 2.5, "edges[1].length"),
    ("edges/2/lanes", 3, "edges[2].lanes"),
    ("edges/2/speed", 3, "edges[2].speed: unknown field"),
    ("edges/3", {"from": "J2", "to": "J2", "length": 1}, "edges[3]: an edge from 'J2' to itself"),
    ("edges/4", {"from": "L", "to": "J2", "length": 1}, "edges[4]: duplicate edge"),
    ("edges/4/length", DELETE, "edges[4].length: missing"),
    ("nodes/L/role", "junction", "nodes: no excavator (load) node"),
    ("nodes/D/role", "start", "nodes: no fill area (dump) node"),
    ("nodes/J3/role", "bridge", "nodes.J3.role: must be one of"),
    ("nodes/J3/xy", [1], "nodes.J3.xy"),
    ("nodes/J3/xy", DELETE, "nodes.J3.xy: missing"),
    ("nodes/L/capacity", 0, "nodes.L.capacity"),
    ("nodes/Z", {"xy": [20, 20], "role": "junction"}, "nodes: unreachable from truck 0's start 'P': Z"),
    ("trucks/1/start", "J2", "trucks[1].start: 'J2' is on a single-lane edge"),
    ("trucks/1/start", "W", "trucks[1].start: unknown node 'W'"),
    ("trucks/1/id", 0, "trucks[1].id: duplicate truck id 0"),
    ("trucks/1/id", 5, "trucks: ids must be 0..1"),
    ("trucks/1", DELETE, "trucks: must list at least two trucks"),
    ("task/target_loads", 0, "task.target_loads"),
    ("task/load_steps", "two", "task.load_steps"),
    ("task/haul", 1, "task.haul: unknown field"),
    ("scale_m", -1, "scale_m: must be a positive finite number, got -1"),
    ("name", DELETE, "name: missing"),
    ("tasks", {"target_loads": 2},
     "tasks: unknown field (a site has name, scale_m, nodes, edges, task, trucks, origin)"),
    ("scale", 2.0, "scale: unknown field"),
    ("bogus", 3, "bogus: unknown field"),
    ("trucks/1/strat", "Q", "trucks[1].strat: unknown field"),
    ("nodes/J3/xy", [float("nan"), -4], "nodes.J3.xy: must be finite numbers, got [nan, -4]"),
    ("nodes/J3/xy", [float("inf"), 0], "nodes.J3.xy: must be finite numbers, got [inf, 0]"),
    ("nodes/P/xy", [0, float("-inf")], "nodes.P.xy: must be finite numbers"),
    ("scale_m", float("nan"), "scale_m: must be a positive finite number, got nan"),
    ("scale_m", float("inf"), "scale_m: must be a positive finite number, got inf"),
]


@pytest.mark.parametrize(("path", "value", "message"), CASES, ids=[c[2][:40] for c in CASES])
def test_each_error_names_its_field(path: str, value: object, message: str) -> None:
    with pytest.raises(SiteError) as err:
        parse_site(mutate(path, value))
    text = str(err.value)
    assert message in text
    assert "\n" not in text


def test_start_beyond_capacity() -> None:
    data = default_data()
    data["nodes"]["P"]["capacity"] = 1
    data["trucks"][1]["start"] = "P"
    with pytest.raises(SiteError, match=r"trucks\[1\]\.start: 'P' holds 1 truck"):
        parse_site(data)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_sites_are_valid(name: str) -> None:
    site = load_site(name)
    assert site.n_trucks >= 2
    assert any(e.single_lane for e in site.edges)
    assert len(site.sha256) == 64


def test_shipped_sites_cover_three_trucks_and_two_bottlenecks() -> None:
    assert load_site("three-trucks").n_trucks == 3
    assert sum(e.single_lane for e in load_site("two-bottlenecks").edges) == 2


def test_cell_graph_of_default() -> None:
    site = load_site("default")
    g = site.graph
    assert g.n_cells == 7 + 4 + 4 + 4  # nodes + interior cells of the three length-5 edges
    lane = [c for c in range(g.n_cells) if g.cell_edge[c] == 2]
    assert all(g.capacity[c] == 1 for c in lane)
    assert g.distance[site.node_index["D"], site.node_index["L"]] == 7  # 1 + 5 + 1 along the lane


@pytest.mark.parametrize("name", SHIPPED)
def test_next_cell_follows_the_exits_and_stays_put_for_a_wait_or_a_missing_exit(name: str) -> None:
    g = load_site(name).graph
    for c in range(g.n_cells):
        assert g.next_cell(c, 0) == c
        for k in range(g.max_degree):
            nb = int(g.neighbors[c, k])
            assert g.next_cell(c, k + 1) == (c if nb < 0 else nb)
        # a peer's broadcast action is read as it came: out of range means staying put, not an error
        assert g.next_cell(c, g.max_degree + 1) == g.next_cell(c, -1) == c


def test_cli_validate_bad_file_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(mutate("edges/2/to", "X")))
    proc = subprocess.run(
        [sys.executable, "-m", "tools", "site", "validate", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "edges[2].to: unknown node 'X'" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(("line", "message"), [
    ("tasks: {target_loads: 2}", "tasks: unknown field (a site has name, scale_m, nodes, edges, task, trucks, origin)"),
    ("scale: 2.0", "scale: unknown field"),
    ("bogus: 3", "bogus: unknown field"),
])
def test_cli_validate_top_level_typo_one_line(tmp_path: Path, line: str, message: str) -> None:
    site = tmp_path / "typo.yaml"
    site.write_text(shipped_site_path("default").read_text() + line + "\n")
    proc = _site_cli("validate", str(site), cwd=tmp_path)
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"coophaul site: error: {site}: {message}"), proc.stderr


def test_shipped_site_hashes_are_unchanged() -> None:
    assert {name: load_site(name).sha256[:16] for name in SHIPPED} == {
        "default": "7e8e89258bb76e16", "three-trucks": "4daa031791e2cad5", "two-bottlenecks": "43eb04e77b41ed96",
        "queue-3": "ee2ba5d64a32ac88", "queue-4": "3d55d9bbf2ebe3da", "reroute-3": "1c9d2bf6a6db876d",
        "bottlenecks-4": "812f68ff70a21443", "large-pit-8": "5a0b3769c509ea69", "queue-8": "19dac57da832fb4a"}


def test_cli_validate_not_yaml(tmp_path) -> None:
    bad = tmp_path / "broken.yaml"
    bad.write_text("nodes: [unclosed\n")
    with pytest.raises(SiteError, match="not valid YAML"):
        load_site(bad)


def _site_cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools", "site", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.mark.parametrize(("args", "message"), [
    (["baselines", "default", "--episodes", "-3"], "--episodes: must be >= 1, got -3"),
    (["baselines", "default", "--episodes", "0"], "--episodes: must be >= 1, got 0"),
    (["optimal", "default", "--max-states", "-5"], "--max-states: must be >= 1, got -5"),
    (["optimal", "default", "--max-states", "0"], "--max-states: must be >= 1, got 0"),
    (["show", "default", "--out", "x.txt"], "--out: must be a .png file, got 'x.txt'"),
    (["show", "default", "--out", "/proc/x.png"], "--out: cannot write '/proc/x.png'"),
    (["show", "default", "--out", "sub"], "--out: is a directory"),
])
def test_cli_site_bad_options_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    (tmp_path / "sub").mkdir()
    proc = _site_cli(*args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("coophaul site: error: ") and message in lines[0], proc.stderr
    assert [p.name for p in tmp_path.rglob("*")] == ["sub"]  # nothing written


def test_cli_site_show_prints_the_path_it_wrote(tmp_path: Path) -> None:
    proc = _site_cli("show", "default", "--out", "noext", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "wrote noext.png" and [p.name for p in tmp_path.iterdir()] == ["noext.png"]


BINARY = {"map.png": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "bom.yaml": b"\xff\xfe"}


@pytest.mark.parametrize("name", sorted(BINARY))
@pytest.mark.parametrize("args", [
    ["site", "validate", "{f}"],
    ["site", "show", "{f}", "--out", "out.png"],
    ["train", "--config", "{f}", "--out", "trx", "--quiet"],
    ["train", "--set", "site={f}", "--out", "trx", "--quiet"],
    ["onboard", "--root", "t0", "--truck", "0", "--site", "{f}", "--can-interface", "virtual"],
    ["flash", "bundle", "--target", "t1", "--truck", "0", "--pub", "bundle", "--site", "{f}"],
], ids=lambda a: " ".join(a[:2]) if isinstance(a, list) else a)
def test_cli_binary_site_or_config_is_one_line(tmp_path: Path, args: list[str], name: str) -> None:
    (tmp_path / name).write_bytes(BINARY[name])
    (tmp_path / "bundle").mkdir()
    argv = [a.replace("{f}", name) for a in args]
    proc = subprocess.run([sys.executable, "-m", "tools", *argv], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    # the file as given, or made absolute (train keeps a site path absolute in the run: f"{tmp_path}/{name}")
    assert lines[0].startswith(f"coophaul {args[0]}: error: ") and f"{name}: not a " in lines[0], lines[0]
    assert "not UTF-8 text" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "bundle"])  # nothing written


NOBODY = 65534


def _refused_unreadable(site: Path) -> bool:
    try:
        load_site(site)
    except SiteError as exc:
        return re.fullmatch(r".*site\.yaml: cannot read \(Permission denied\)", str(exc)) is not None
    return False


def test_load_site_of_an_unreadable_file_is_one_line() -> None:
    """Root (as CI runs) reads every file: there the load runs in a child process that gave root up."""
    with tempfile.TemporaryDirectory() as d:
        os.chmod(d, 0o755)  # anyone may look inside (pytest's own tmp_path is root's alone), not read the file
        _unreadable_site_is_refused(Path(d) / "site.yaml")


def _unreadable_site_is_refused(site: Path) -> None:
    site.write_text(yaml.safe_dump(default_data()))
    site.chmod(0)
    if not os.access(site, os.R_OK):
        assert _refused_unreadable(site)
        return
    pid = os.fork()
    if pid == 0:  # the child: never back into pytest
        code = 2
        try:
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            code = 0 if _refused_unreadable(site) else 1
        finally:
            os._exit(code)
    assert os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) == 0


def test_cli_validate_and_show_refuse_a_nan_coordinate(tmp_path: Path) -> None:
    site = tmp_path / "nan.yaml"
    site.write_text(shipped_site_path("default").read_text().replace("xy: [4.5, -4]", "xy: [.nan, -4]"))
    for args in (["validate", str(site)], ["show", str(site), "--out", "map.png"]):
        proc = _site_cli(*args, cwd=tmp_path)
        assert proc.returncode == 2 and proc.stderr.splitlines() == [
            f"coophaul site: error: {site}: nodes.J3.xy: must be finite numbers, got [nan, -4]"], proc.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["nan.yaml"]  # no picture drawn


def test_shared_start_is_a_site_for_the_environment_not_for_the_world(tmp_path: Path) -> None:
    """The environment lets trucks share a start node (starts hold any number); the physical world would put
    them on one point, a collision at t=0, so the world refuses it in one line before it starts."""
    data = mutate("trucks/1/start", "P")
    site = parse_site(data)  # valid for training
    assert site.starts == ("P", "P")
    path = tmp_path / "shared.yaml"
    path.write_text(yaml.safe_dump(data))
    world = subprocess.run([sys.executable, "-m", "firmware_sim", "--site", str(path), "--can-interface", "virtual",
                            "--max-seconds", "0.2"], capture_output=True, text=True, timeout=60, cwd=tmp_path,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
    message = f"{path}: trucks[1].start: 'P' is 0.000 m from truck 0's start 'P'; real trucks need 0.6 m"
    assert world.returncode == 2 and world.stdout == "", world.stdout
    assert len(world.stderr.splitlines()) == 1 and world.stderr.startswith(f"firmware_sim: error: {message}")
    sim = subprocess.run([sys.executable, "-m", "tools", "sim", "--bundle", "nob", "--site", str(path)],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert sim.returncode == 2 and len(sim.stderr.splitlines()) == 1, sim.stderr
    assert sim.stderr.startswith(f"coophaul sim: error: {message}")
    runtime = subprocess.run([sys.executable, "-m", "onboard.runtime", "--root", "noroot", "--truck", "0", "--site",
                              str(path), "--link", "mavlink"], capture_output=True, text=True, timeout=60,
                             cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert runtime.returncode == 2 and len(runtime.stderr.splitlines()) == 1, runtime.stderr  # before its bundle
    assert runtime.stderr.startswith(f"onboard: error: {message}")
    assert [p.name for p in tmp_path.iterdir()] == ["shared.yaml"]
    validate = _site_cli("validate", str(path), cwd=tmp_path)  # valid, and says what the world will refuse
    assert validate.returncode == 0 and ": ok (" in validate.stdout, validate.stderr
    assert validate.stderr.startswith("coophaul site: note: valid for training, but the simulated world and real "
                                      "trucks cannot run it: ") and message in validate.stderr
    as_json = json.loads(_site_cli("validate", str(path), "--json", cwd=tmp_path).stdout)
    assert message in as_json["physical_world_refuses"]
    assert json.loads(_site_cli("validate", "default", "--json", cwd=tmp_path).stdout)["physical_world_refuses"] is None


def test_cli_optimal_out_of_reach_names_the_max_states_asked_for(tmp_path: Path) -> None:
    proc = _site_cli("optimal", "default", "--max-states", "10", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout.strip()
    assert out.startswith("borrow-pit-default: exact search out of reach: more than --max-states 10 states ("), out
    assert "lower bound" in out


def test_cli_validate_a_directory_says_so(tmp_path: Path) -> None:
    (tmp_path / "t0").mkdir()
    proc = _site_cli("validate", "t0", cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.splitlines() == [
        "coophaul site: error: t0: is a directory, not a site file (a YAML file, or one of: default, three-trucks, "
        "two-bottlenecks, queue-3, queue-4, reroute-3, bottlenecks-4, large-pit-8, queue-8)"], proc.stderr


def test_cli_validate_prints_the_sha256_the_bundle_tools_ask_for(tmp_path: Path) -> None:
    proc = _site_cli("validate", "default", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith(f"), sha256 {load_site('default').sha256}"), proc.stdout
    for action in ("verify", "install"):
        help_text = subprocess.run([sys.executable, "-m", "onboard.bundle", action, "--help"], capture_output=True,
                                   text=True, timeout=60, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)})
        assert "as `coophaul site validate SITE` prints it" in " ".join(help_text.stdout.split()), help_text.stdout

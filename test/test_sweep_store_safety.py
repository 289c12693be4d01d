"""The sweep store never loses or overwrites rows: another sweep's table, damaged tables, parts and
manifests, two sweeps on one table, a killed parent with live workers, and unbounded grids.

Each damaged store must give exit 2 with one ``error:`` line naming the file and the way to recover,
leave every file as it was, and resume to the same rows once the named file is dealt with.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vbi_twin.cli.sweep import main as sweep_main
from vbi_twin.sweep.backends import Backend
from vbi_twin.sweep.crossing import evaluate_chunk
from vbi_twin.sweep.grid import SweepGrid, parse_speeds
from vbi_twin.sweep.runner import run_sweep, sweep_fingerprint
from vbi_twin.sweep.store import StoreError, read_table, rows_checksum

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / 'config' / 'lin_trethewey_1990_undamped.yaml'
FAST = ['--set', 'simulation.dt=2e-5']    # 50x the benchmark's step: the same model, fewer steps
SPEEDS = '100:200:6'
SLOW = ['--set', 'simulation.dt=2e-6']    # ~10^4 steps per crossing: slow enough to act mid-run


def _child_env() -> dict:
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get('PYTHONPATH')])))


def sweep(out: Path, *extra: str, speeds: str = SPEEDS) -> list[str]:
    return [str(SCENARIO), '--speeds', speeds, '--workers', '1', '--chunk-size', '2', '--no-progress',
            '--json', '--out', str(out), *FAST, *extra]


def run_cli(capsys, args: list[str]) -> tuple[int, str, str]:
    code = sweep_main(['sweep', *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> bytes), lock files aside."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob('*'))
            if p.is_file() and not p.name.endswith('.lock')}


def assert_refused(code: int, err: str, *fragments: str) -> None:
    """Exit 2, exactly one ``error:`` line, no traceback, naming every fragment."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith('error: '), err
    assert 'Traceback' not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def interrupted_sweep(out: Path, stop_at_chunk: int = 2) -> None:
    """A sweep of SPEEDS (chunks of 2) that stops with an error at ``stop_at_chunk``: the finished
    chunks' parts stay on disk, as after a crash."""
    def evaluator(task):
        if task.index == stop_at_chunk:
            raise RuntimeError('stopped on purpose')
        return evaluate_chunk(task)

    with pytest.raises(RuntimeError, match='on purpose'):
        run_sweep(SCENARIO, SweepGrid(speeds=parse_speeds(SPEEDS)), overrides=['simulation.dt=2e-5'],
                  out=out, chunk_size=2, evaluator=evaluator, progress=False,
                  backend=Backend('serial', 1))
    assert sorted(p.name for p in (out.parent / (out.name + '.parts')).iterdir()) == [
        'chunk-000000.json', 'chunk-000001.json', 'manifest.json']


@pytest.fixture(scope='module')
def reference_rows(tmp_path_factory) -> list[dict]:
    """The uninterrupted sweep's table rows."""
    out = tmp_path_factory.mktemp('reference') / 'T.csv'
    assert sweep_main(['sweep', *sweep(out)]) == 0
    return read_table(out)


# -- 1. a finished table of another sweep ------------------------------------------------------------
def test_finished_table_of_another_sweep_is_refused_not_overwritten(tmp_path, capsys, reference_rows):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out))[0] == 0
    before = snapshot(tmp_path)
    code, _, err = run_cli(capsys, sweep(out, '--set', 'vehicles.0.speed=0.6'))
    assert_refused(code, err, str(out), 'different scenario', '--fresh', 'another --out')
    assert snapshot(tmp_path) == before
    # the way out named by the message works: --fresh replaces the table with the new sweep's
    code, stdout, _ = run_cli(capsys, sweep(out, '--set', 'vehicles.0.speed=0.6', '--fresh'))
    assert code == 0 and json.loads(stdout)['computed_rows'] == 6
    meta = json.loads((tmp_path / 'T.csv.meta.json').read_text())
    assert meta['fingerprint'] == sweep_fingerprint(SCENARIO, ['simulation.dt=2e-5', 'vehicles.0.speed=0.6'])


def test_rerun_of_the_same_sweep_resumes_everything(tmp_path, capsys, reference_rows):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out))[0] == 0
    code, stdout, _ = run_cli(capsys, sweep(out))
    assert code == 0 and json.loads(stdout)['resumed_rows'] == 6
    assert read_table(out) == reference_rows


def test_a_table_without_its_metadata_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / 'T.csv'
    out.write_text('my own data\n')
    code, _, err = run_cli(capsys, sweep(out))
    assert_refused(code, err, str(out), 'T.csv.meta.json', '--fresh')
    assert out.read_text() == 'my own data\n'


def test_a_smaller_grid_does_not_drop_rows_of_a_finished_table(tmp_path, capsys):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out))[0] == 0
    before = snapshot(tmp_path)
    code, _, err = run_cli(capsys, sweep(out, speeds='100,120'))
    assert_refused(code, err, str(out), '4 row(s)', 'not in this grid')
    assert snapshot(tmp_path) == before


def test_a_larger_grid_extends_the_table_with_indexes_of_the_new_grid(tmp_path, capsys, reference_rows):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out, speeds='140,160'))[0] == 0
    code, stdout, _ = run_cli(capsys, sweep(out))
    assert code == 0 and json.loads(stdout)['resumed_rows'] == 2
    assert read_table(out) == reference_rows


# -- 2. a damaged finished table ---------------------------------------------------------------------
@pytest.mark.parametrize('damage, fragment', [
    (lambda text: text.replace(',daf,', ',dafx,', 1), 'changed since the sweep wrote it'),
    (lambda text: text.replace(text.splitlines()[3].split(',')[8], '1.5', 1), 'changed since the sweep wrote it'),
])
def test_a_changed_finished_table_is_refused_and_kept(tmp_path, capsys, damage, fragment):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out))[0] == 0
    out.write_text(damage(out.read_text()))
    before = snapshot(tmp_path)
    code, _, err = run_cli(capsys, sweep(out))
    assert_refused(code, err, str(out), fragment, '--fresh')
    assert snapshot(tmp_path) == before


def test_reading_a_table_with_a_renamed_column_names_it(tmp_path):
    out = tmp_path / 'T.csv'
    sweep_main(['sweep', *sweep(out)])
    out.write_text(out.read_text().replace(',daf,', ',dafx,', 1))
    with pytest.raises(StoreError, match=r"missing \['daf'\], unknown \['dafx'\]"):
        read_table(out)


def test_non_utf8_table_is_refused_naming_it(tmp_path, capsys):
    out = tmp_path / 'T.csv'
    assert run_cli(capsys, sweep(out))[0] == 0
    out.write_bytes(b'\xff\xfe' + out.read_bytes()[2:])
    (tmp_path / 'T.csv.meta.json').write_text(json.dumps(dict(
        json.loads((tmp_path / 'T.csv.meta.json').read_text()),
        sha256=hashlib.sha256(out.read_bytes()).hexdigest())))   # checksum matches: parsing fails
    code, _, err = run_cli(capsys, sweep(out))
    assert_refused(code, err, str(out), 'not UTF-8')


# -- 3, 4. damaged parts and manifests ----------------------------------------------------------------
def _part(out: Path, index: int) -> Path:
    return out.parent / (out.name + '.parts') / f'chunk-{index:06d}.json'


def _drop_daf(part: Path, fix_checksum: bool) -> None:
    data = json.loads(part.read_text())
    del data['rows'][0]['daf']
    if fix_checksum:
        data['sha256'] = rows_checksum(data['rows'])
    part.write_text(json.dumps(data))


def _set_daf(part: Path, value: float) -> None:
    data = json.loads(part.read_text())
    data['rows'][1]['daf'] = value
    part.write_text(json.dumps(data, allow_nan=True))


@pytest.mark.parametrize('damage, name, fragment', [
    (lambda out: _drop_daf(_part(out, 1), fix_checksum=False), 'chunk-000001.json', 'sha256 differs'),
    (lambda out: _drop_daf(_part(out, 1), fix_checksum=True), 'chunk-000001.json', "missing ['daf']"),
    (lambda out: _set_daf(_part(out, 0), 1.0), 'chunk-000000.json', 'sha256 differs'),
    (lambda out: _set_daf(_part(out, 0), math.nan), 'chunk-000000.json', 'sha256 differs'),
    (lambda out: _part(out, 1).write_bytes(_part(out, 1).read_bytes()[:40]), 'chunk-000001.json', 'JSONDecodeError'),
    (lambda out: _part(out, 0).write_bytes(b'\xff\xfe\x00'), 'chunk-000000.json', 'UnicodeDecodeError'),
    (lambda out: _part(out, 0).write_text('[1, 2]'), 'chunk-000000.json', 'not a sweep part'),
])
def test_a_damaged_part_is_named_and_nothing_is_deleted(tmp_path, capsys, reference_rows, damage, name, fragment):
    out = tmp_path / 'T.csv'
    interrupted_sweep(out)
    damage(out)
    before = snapshot(tmp_path)
    code, _, err = run_cli(capsys, sweep(out))
    assert_refused(code, err, name, fragment, f'remove {name}')
    assert snapshot(tmp_path) == before and not out.exists()
    # recovering as told: the damaged part is recomputed, the others are kept, rows as uninterrupted
    (out.parent / (out.name + '.parts') / name).unlink()
    code, stdout, _ = run_cli(capsys, sweep(out))
    assert code == 0 and json.loads(stdout)['resumed_rows'] == 2
    assert read_table(out) == reference_rows


@pytest.mark.parametrize('content', [b'{"fingerprint": ', b'[1]', b'\xff\xfe', b'{"fingerprint": null}'])
def test_a_damaged_manifest_is_named_and_nothing_is_deleted(tmp_path, capsys, content):
    out = tmp_path / 'T.csv'
    interrupted_sweep(out)
    (out.parent / 'T.csv.parts' / 'manifest.json').write_bytes(content)
    before = snapshot(tmp_path)
    code, _, err = run_cli(capsys, sweep(out))
    assert_refused(code, err, 'manifest.json', '--fresh')
    assert snapshot(tmp_path) == before


def test_resume_after_a_crash_between_table_and_metadata(tmp_path, capsys, reference_rows, monkeypatch):
    """The table is written, the run dies before its metadata: the next run resumes from the parts."""
    from vbi_twin.sweep import store as store_module
    out = tmp_path / 'T.csv'
    real = store_module.atomic_write_bytes

    def dies_at_metadata(path, data):
        if Path(path).name == 'T.csv.meta.json':
            raise KeyboardInterrupt
        return real(path, data)

    monkeypatch.setattr(store_module, 'atomic_write_bytes', dies_at_metadata)
    code, _, err = run_cli(capsys, sweep(out))
    assert code == 1 and out.exists() and (tmp_path / 'T.csv.parts').is_dir(), err
    monkeypatch.setattr(store_module, 'atomic_write_bytes', real)
    code, stdout, err = run_cli(capsys, sweep(out))
    assert code == 0, err
    assert json.loads(stdout)['resumed_rows'] == 6
    assert read_table(out) == reference_rows and not (tmp_path / 'T.csv.parts').exists()


# -- 5. two sweeps on one table ---------------------------------------------------------------------
def slow_sweep_command(out: Path, workers: int) -> list[str]:
    return [sys.executable, '-m', 'vbi_twin.cli.sweep', 'sweep', str(SCENARIO), '--speeds', '100:200:48',
            '--workers', str(workers), '--chunk-size', '1', '--out', str(out), '--json', '--no-progress', *SLOW]


def wait_for_parts(proc: subprocess.Popen, parts: Path, count: int, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.is_dir() and len(list(parts.glob('chunk-*.json'))) >= count:
            return
        time.sleep(0.01)
    raise AssertionError(f'the sweep did not write {count} parts while running (rc {proc.poll()})')


@pytest.mark.subprocess
def test_a_second_sweep_on_the_same_table_is_refused_while_the_first_runs(tmp_path, capsys):
    out = tmp_path / 'T.csv'
    first = subprocess.Popen(slow_sweep_command(out, 1), cwd=ROOT, env=_child_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        wait_for_parts(first, tmp_path / 'T.csv.parts', 1)
        second = subprocess.run(slow_sweep_command(out, 1), cwd=ROOT, env=_child_env(), capture_output=True,
                                text=True, timeout=60)
        assert_refused(second.returncode, second.stderr, str(out), 'another sweep is writing', 'T.csv.lock')
        assert first.poll() is None            # the first one is undisturbed ...
        stdout, stderr = first.communicate(timeout=120)
        assert first.returncode == 0, stderr
        assert json.loads(stdout)['computed_rows'] == 48
        rows = read_table(out)                 # ... and its table complete
        assert [r['speed_mps'] for r in rows] == list(parse_speeds('100:200:48'))
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()


# -- 6. workers die with their parent ---------------------------------------------------------------
def _children_by_parent() -> dict[int, list[int]]:
    children: dict[int, list[int]] = {}
    for entry in Path('/proc').iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / 'stat').read_text()
            except OSError:
                continue
            ppid = int(stat.rsplit(')', 1)[1].split()[1])
            children.setdefault(ppid, []).append(int(entry.name))
    return children


def descendants(pid: int) -> list[int]:
    children, found, todo = _children_by_parent(), [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def is_running(pid: int) -> bool:
    try:
        state = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except OSError:
        return False
    return state not in ('Z', 'X')


@pytest.mark.subprocess
@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='reads /proc')
def test_workers_and_resource_tracker_die_with_a_killed_parent(tmp_path):
    out = tmp_path / 'T.csv'
    proc = subprocess.Popen(slow_sweep_command(out, 2), cwd=ROOT, env=_child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    helpers: list[int] = []
    try:
        wait_for_parts(proc, tmp_path / 'T.csv.parts', 1)
        helpers = descendants(proc.pid)
        assert len(helpers) >= 3, helpers      # 2 workers and the resource tracker
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(is_running(pid) for pid in helpers):
            time.sleep(0.05)
        assert not [pid for pid in helpers if is_running(pid)], 'processes left behind by the killed sweep'
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in helpers:            # never leave them behind, even when the test fails
            if is_running(pid):
                os.kill(pid, signal.SIGKILL)


# -- 7. bounded grids -------------------------------------------------------------------------------
def _limited_memory() -> None:
    limit = 2 * 1024**3
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


@pytest.mark.parametrize('args, fragment', [
    (['--speeds', '0.3:0.8:1000000000'], '--speeds: COUNT must be in 1..100000'),
    (['--speeds', '0.3:0.8:100000', '--road-classes', 'A', '--seeds', '1000000'], 'at most 1000000'),
    (['--speeds', '0.5', '--road-classes', 'A', '--seeds', '2000000'], '--seeds: count must be in 1..1000000'),
    (['--speeds', '0.5', '--chunk-size', '100000000'], '--chunk-size: must be in 1..10000'),
])
@pytest.mark.subprocess
def test_unbounded_grids_are_refused_at_once(tmp_path, args, fragment):
    command = [sys.executable, '-m', 'vbi_twin.cli.sweep', 'sweep', str(ROOT / 'config' / 'lab_beam.yaml'),
               *args, '--out', str(tmp_path / 'T.csv'), '--no-progress']
    proc = subprocess.run(command, cwd=ROOT, env=_child_env(), capture_output=True, text=True, timeout=60,
                          preexec_fn=_limited_memory)
    assert_refused(proc.returncode, proc.stderr, fragment)
    assert not any(tmp_path.iterdir())     # nothing written


@pytest.mark.subprocess
@pytest.mark.timing
def test_an_unbounded_grid_is_refused_in_the_time_of_a_help_text(tmp_path):
    # refused before any work: no slower than twice the command's --help (start-up and argument parsing)
    base = [sys.executable, '-m', 'vbi_twin.cli.sweep', 'sweep']
    refuse = base + [str(ROOT / 'config' / 'lab_beam.yaml'), '--speeds', '0.3:0.8:1000000000', '--out',
                     str(tmp_path / 'T.csv'), '--no-progress']

    def wall(command: list[str]) -> float:
        t0 = time.monotonic()
        subprocess.run(command, cwd=ROOT, env=_child_env(), capture_output=True, timeout=60)
        return time.monotonic() - t0

    refused = min(wall(refuse) for _ in range(3))
    help_text = min(wall(base + ['--help']) for _ in range(3))
    assert refused < 2.0 * help_text, (refused, help_text)

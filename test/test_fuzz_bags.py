"""Property test of random bag damage (seeded, bounded): every outcome of ``bag compare``, ``bag info`` and
``calibrate --bag`` is a result, a one-line exit-2 error or a flagged partial result; never a traceback,
a silent number from corrupted content, exit 1 for bad input, or a hang.

Damage is drawn from two families, on real mcap and sqlite3 bags:

- **content** (the bag is rewritten intact, with corrupted samples): gaps, NaN/inf, spikes, duplicated
  messages, swapped or reversed stamps, payloads cut short or replaced by random bytes, a topic of
  another type. The content is known to be corrupt, so a result must be flagged ``partial``.
- **storage** (bytes of the files): truncation, overwritten bytes, an 8-byte file, a missing, corrupt or
  lying ``metadata.yaml``. Overwritten payload bytes of an mcap chunk cannot always be seen (rosbags
  stores no chunk CRC; docs/bags.md), so here a result need not be flagged, but must hold numbers.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from bagtools import rewrite_bag, storage_file

from vbi_twin import bags
from vbi_twin.analysis.synth import SynthOptions, synth_bag
from vbi_twin.analysis.twin import twin_signals
from vbi_twin.cli import main
from vbi_twin.signals.dsp import MAX_FILLED_SAMPLES

pytestmark = pytest.mark.slow      # module fixtures that simulate or write bags for seconds

ROOT = Path(__file__).resolve().parent.parent
LAB = ROOT / 'config' / 'lab_beam.yaml'
CASES_PER_STORAGE = 10
SECONDS_PER_RUN = 60          # a hang is a failure, not a stuck CI job
METRICS = ('correlation', 'rms_error', 'nrmse', 'peak_ratio', 'lag_s')


@pytest.fixture(scope='module')
def twin():
    return twin_signals(LAB)


@pytest.fixture(scope='module')
def clean(tmp_path_factory, twin):
    root = tmp_path_factory.mktemp('fuzz')
    out = {}
    for storage in ('mcap', 'sqlite3'):
        out[storage] = root / f'clean_{storage}'
        synth_bag(twin, out[storage], SynthOptions(rate_hz=128.0, noise_std=1e-3, seed=2, delay_s=1.0,
                                                   storage=storage))
    return out


# ------------------------------------------------------------------------------------------------
# content damage: imu_edit(topic, stamps, logs, acc) or raw_edit(message) for bagtools.rewrite_bag

def _content_damage(rng: np.random.Generator):
    """(label, imu_edit, raw_edit): one random corruption of the IMU content, always a real one."""
    kind = rng.choice(['gap', 'non_finite', 'spike', 'duplicate', 'swap', 'reverse', 'short_payload',
                       'random_payload', 'wrong_type'])
    target = rng.choice(['/bridge/imu/midspan', '/bridge/imu/quarter_span'])
    lo = int(rng.integers(150, 500))

    def on_target(edit):
        def imu_edit(topic, stamps, logs, acc):
            return edit(stamps, logs, acc) if topic == target else (stamps, logs, acc)
        return imu_edit

    if kind == 'gap':
        n = int(rng.integers(MAX_FILLED_SAMPLES + 1, 300))   # up to 3 dropped samples are filled, not damage
        return f'gap of {n} samples in {target}', on_target(
            lambda s, lg, a: (np.delete(s, range(lo, lo + n)), np.delete(lg, range(lo, lo + n)),
                              np.delete(a, range(lo, lo + n), axis=0))), None
    if kind in ('non_finite', 'spike'):
        values = [np.nan, np.inf, -np.inf] if kind == 'non_finite' else [1e300, -1e300, 3e5]
        value = float(rng.choice(values))
        idx = rng.choice(np.arange(lo, lo + 100), size=int(rng.integers(1, 5)), replace=False)

        def put(s, lg, a):
            a[idx, 2] = value
            return s, lg, a
        return f'{value} at {len(idx)} samples of {target}', on_target(put), None
    if kind == 'duplicate':
        idx = np.sort(np.concatenate([np.arange(702), rng.integers(0, 702, int(rng.integers(1, 20)))]))
        return f'duplicated messages in {target}', on_target(lambda s, lg, a: (s[idx], lg[idx], a[idx])), None
    if kind == 'swap':
        pairs = int(rng.integers(1, 30))

        def swap(s, lg, a):
            s = s.copy()
            for i in rng.integers(1, len(s) - 2, pairs):
                s[i], s[i + 1] = s[i + 1], s[i]
            return s, lg, a
        return f'{pairs} swapped stamp pairs in {target}', on_target(swap), None
    if kind == 'reverse':
        return f'reversed stamps in {target}', on_target(lambda s, lg, a: (s[::-1].copy(), lg, a)), None
    if kind in ('short_payload', 'random_payload'):
        which = set(int(i) for i in rng.integers(0, 702, int(rng.integers(1, 4))))
        count = {'n': 0}

        def raw_edit(msg):
            if msg.topic != target:
                return msg
            count['n'] += 1
            if count['n'] - 1 not in which:
                return msg
            if kind == 'short_payload':
                return msg._replace(data=msg.data[:int(rng.integers(0, len(msg.data)))])
            return msg._replace(data=b'\x00\x01\x00\x00' + rng.bytes(len(msg.data) - 4))
        return f'{kind} in {target}', None, raw_edit
    return 'Imu messages on /vehicle/position', None, lambda msg: msg._replace(
        data=bags.encode_imu_batch([msg.timestamp_ns], [[0.0, 0.0, 9.8]], 'x')[0]) if (
        msg.topic == '/vehicle/position') else msg


def _raw_copy(src: Path, dst: Path, raw_edit) -> Path:
    """Copy a bag message by message through ``raw_edit`` (payloads kept as bytes, even invalid ones)."""
    info = bags.bag_info(src)
    with bags.BagRecorder(dst, info.storage, custom_data=info.custom_data) as rec:
        for msg in bags.iter_raw(src):
            new = raw_edit(msg)
            rec.write(new.topic, new.msgtype, new.timestamp_ns, new.data)
    return dst


# ------------------------------------------------------------------------------------------------
# storage damage

def _storage_damage(rng: np.random.Generator, bag: Path) -> str:
    kind = rng.choice(['truncate', 'overwrite', 'eight_bytes', 'no_metadata', 'corrupt_metadata',
                       'lying_metadata'])
    f = storage_file(bag)
    meta = bag / 'metadata.yaml'
    data = bytearray(f.read_bytes())
    if kind == 'truncate':
        cut = int(len(data) * rng.uniform(0.05, 0.95))
        f.write_bytes(bytes(data[:cut]))
        return f'storage truncated to {cut} of {len(data)} bytes'
    if kind == 'overwrite':
        at, n = int(rng.integers(0, len(data) - 64)), int(rng.integers(1, 2000))
        data[at:at + n] = rng.bytes(min(n, len(data) - at))
        f.write_bytes(bytes(data))
        return f'{n} bytes overwritten at offset {at}'
    if kind == 'eight_bytes':
        f.write_bytes(bytes(data[:8]))
        return 'an 8-byte storage file'
    if kind == 'no_metadata':
        meta.unlink()
        return 'metadata.yaml removed'
    text = meta.read_text()
    if kind == 'corrupt_metadata':
        at = int(rng.integers(0, len(text)))
        meta.write_text(text[:at] + rng.choice(['\n  : [ {\n', '\t\x00', '}}}', '&a *b']) + text[at:])
        return f'metadata.yaml corrupted at character {at}'
    meta.write_text(re.sub(r'message_count: \d+', f'message_count: {int(rng.integers(0, 10**6))}', text))
    return 'metadata.yaml with wrong message counts'


# ------------------------------------------------------------------------------------------------
# the property

class _HangError(Exception):
    """A command that ran longer than SECONDS_PER_RUN."""


def _run(capsys, argv: list[str]) -> tuple[int, str, list[str]]:
    def alarm(*_):
        raise _HangError(f'{argv} ran longer than {SECONDS_PER_RUN} s')
    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(SECONDS_PER_RUN)
    try:
        code = main([str(a) for a in argv])       # an exception here is a traceback: the test fails
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def _check_outcome(label: str, argv: list[str], code: int, out: str, err: list[str], content_corrupt: bool) -> None:
    where = f'{label}: {" ".join(map(str, argv[:2]))}'
    assert code in (0, 2), f'{where}: exit {code}: {err[-3:]}'
    if code == 2:
        errors = [line for line in err if line.startswith('error:')]
        assert len(errors) == 1, f'{where}: {err}'
        assert not any('Traceback' in line or line.startswith('  File ') for line in err), where
        return
    if '--json' not in argv:
        return
    data = json.loads(out)
    if argv[1] == 'compare':
        rows = [*data['sensors'].values(), *([data['vehicle']] if data['vehicle'] else [])]
        for row in rows:
            for key in METRICS:
                assert row[key] is not None and math.isfinite(row[key]), f'{where}: {key} = {row[key]}'
        if content_corrupt:
            assert data['partial'] is True, f'{where}: corrupted content compared as if intact'
    elif argv[0] == 'calibrate':
        assert all(math.isfinite(v) for v in data['fitted'].values()), where
        if content_corrupt:
            assert data['partial'] is True, f'{where}: corrupted content fitted as if intact'


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_random_bag_damage_is_named_flagged_or_refused(tmp_path, clean, twin, capsys, monkeypatch, storage):
    monkeypatch.setattr('vbi_twin.analysis.twin.crossing_signals', lambda *a, **k: twin)   # simulate once
    rng = np.random.default_rng(20261215 + (storage == 'sqlite3'))
    outcomes: dict[str, int] = {}
    for case in range(CASES_PER_STORAGE):
        bag = tmp_path / f'case{case}'
        if rng.random() < 0.6:
            label, imu_edit, raw_edit = _content_damage(rng)
            if imu_edit is not None:
                rewrite_bag(clean[storage], bag, imu_edit)
            else:
                _raw_copy(clean[storage], bag, raw_edit)
            content_corrupt = True
        else:
            shutil.copytree(clean[storage], bag)
            label = _storage_damage(rng, bag)
            content_corrupt = False
        runs = [['bag', 'compare', bag, '--scenario', LAB, '--json'],
                ['bag', 'compare', bag, '--scenario', LAB, '--json', '--allow-partial'],
                ['bag', 'info', bag, '--json']]
        if case % 3 == 0:
            runs.append(['calibrate', LAB, '--bag', bag, '--allow-partial', '--json'])
        for argv in runs:
            code, out, err = _run(capsys, argv)
            _check_outcome(label, argv, code, out, err, content_corrupt)
            outcomes[f'{argv[1]} {code}'] = outcomes.get(f'{argv[1]} {code}', 0) + 1
    # the draw exercised both refusals and results
    assert outcomes.get('compare 2', 0) > 0 and outcomes.get('compare 0', 0) > 0, outcomes

"""Reads the β/z traces that `tempo meta` writes (RUN/traces.mcap, channel /meta) and prints,
per run: β at the switches (β > 0.5, t ≥ 1) and between them (quantiles), and how much of the
code at the middle of each true segment a linear map explains (R²) from the segment's net
displacement, its subgoal (one-hot) and its order in the trajectory (one-hot).

    pip install numpy mcap
    python3 results/meta-cpu/traces.py WORK/frozen-a0.17-s0 [RUN …]
"""
import json, os, sys
import numpy as np
from mcap.reader import make_reader

MOVES = [(-1, 0), (0, 1), (1, 0), (0, -1)]  # the four actions' (row, column) steps


def trajectories(run):
    path = os.path.join(run, 'traces.mcap')
    steps = {}
    with open(path, 'rb') as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic == '/meta':
                d = json.loads(message.data)
                steps.setdefault(d['trajectory'], []).append(d)
    if not steps:
        sys.exit(f'{path}: no /meta messages (is it a `tempo meta` trace?)')
    return [sorted(s, key=lambda d: d['t']) for s in steps.values()]


def segments(traj):
    """(displacement, mid-segment code, subgoal, order) per true segment."""
    starts = [0] + [d['t'] for d in traj[1:] if d['switch']] + [len(traj)]
    out = []
    for k, (a, b) in enumerate(zip(starts, starts[1:])):
        seg = traj[a:b]
        move = np.sum([MOVES[d['action']] for d in seg], axis=0)
        out.append((move, np.array(seg[(len(seg) - 1) // 2]['z']), seg[-1]['subgoal'], k))
    return out


def r2(x, y):
    x1 = np.c_[x, np.ones(len(x))]
    coef, *_ = np.linalg.lstsq(x1, y, rcond=None)
    res = y - x1 @ coef
    return 1 - (res ** 2).sum() / ((y - y.mean(0)) ** 2).sum()


for run in sys.argv[1:] or sys.exit(__doc__):
    trajs = trajectories(run)
    beta = np.array([d['beta'] for t in trajs for d in t[1:]])
    hold, switch = beta[beta <= 0.5], beta[beta > 0.5]
    q = lambda v: ' / '.join(f'{x:.3f}' for x in np.quantile(v, [0.1, 0.5, 0.9])) if len(v) else '-'
    segs = [s for t in trajs for s in segments(t)]
    z = np.array([s[1] for s in segs])
    onehot = lambda i: np.eye(max(s[i] for s in segs) + 1)[[s[i] for s in segs]]
    print(f'{os.path.basename(os.path.normpath(run))}: {len(trajs)} trajectories, {len(beta)} steps t ≥ 1')
    print(f'  β at switches ({len(switch)}) 10/50/90%: {q(switch)}; between ({len(hold)}): {q(hold)}')
    print(f'  {len(segs)} segments; R² of the code from displacement {r2(np.array([s[0] for s in segs]), z):.2f}, '
          f'subgoal {r2(onehot(2), z):.2f}, order {r2(onehot(3), z):.2f}')

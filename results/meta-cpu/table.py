"""Tabulates the runs of results/meta-cpu/run.sh: WORK/<base>-a<α>-s<seed>[-<embedder>]/summary.json
→ OUT/runs.csv (one row per run), and prints REPORT.md's table (mean ± population sd over seeds
per base × embedder × α; the embedder is `last` unless the folder names another).

    python3 results/meta-cpu/table.py WORK [OUT]      # OUT defaults to this folder
"""
import csv, glob, json, os, re, statistics as st, sys

work = sys.argv[1]
out = sys.argv[2] if len(sys.argv) > 2 else os.path.dirname(os.path.abspath(__file__))
os.makedirs(out, exist_ok=True)
rows = []
for path in glob.glob(os.path.join(work, '*-a*-s*', 'summary.json')):
    name = os.path.basename(os.path.dirname(path))
    match = re.match(r'([a-z]+)-a([\d.]+)-s(\d+)(?:-([a-z]+))?$', name)
    if not match:
        sys.exit(f'{path}: expected a folder named <base>-a<α>-s<seed>[-<embedder>], got {name}')
    base, alpha, seed, embedder = match.groups()
    d = json.load(open(path))
    m = d['metrics']
    row = dict(base=base, embedder=embedder or 'last', kl_weight=float(alpha), seed=int(seed),
               seconds=round(d['seconds'], 1),
               final_nll=d['final_train']['nll'], final_kl=d['final_train']['kl'])
    row.update({k: v for k, v in m.items() if k not in ('boundaries', 'code_centroids')})
    row.update({f'boundaries_{k}': v for k, v in m['boundaries'].items()})
    rows.append(row)
if not rows:
    sys.exit(f'no runs under {work}: expected {work}/<base>-a<α>-s<seed>/summary.json')
order = ['frozen', 'cotrain', 'forced']
rows.sort(key=lambda r: (r['embedder'] != 'last', r['embedder'], order.index(r['base']), r['kl_weight'], r['seed']))
with open(os.path.join(out, 'runs.csv'), 'w', newline='') as f:
    w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
    w.writeheader()
    w.writerows(rows)

cols = [('rate', 'rate/step'), ('rate_per_trajectory', 'rate/traj'), ('distortion', 'distortion'),
        ('switches_per_trajectory', 'switches/traj'), ('beta_ambiguous', 'β∈[.1,.9]'),
        ('precision', 'precision'), ('recall', 'recall'), ('f1', 'F1'), ('code_accuracy', 'code acc')]
groups = {}
for r in rows:
    label = r['base'] if r['embedder'] == 'last' else f"{r['base']}, embedder {r['embedder']}"
    groups.setdefault((label, r['kl_weight']), []).append(r)
lines = ['| base | α | seeds | ' + ' | '.join(c[1] for c in cols) + ' |', '|' + '---|' * (3 + len(cols))]
for (base, alpha), rs in groups.items():
    cells = []
    for key, _ in cols:
        v = [float(r[key]) for r in rs]
        mean = st.mean(v)
        fmt = '{:.2f}' if abs(mean) >= 10 else '{:.3f}'
        cells.append((fmt + ' ± ' + fmt).format(mean, st.pstdev(v)) if len(v) > 1 else fmt.format(mean))
    seeds = ','.join(str(r['seed']) for r in rs)
    lines.append(f'| {base} | {alpha:g} | {seeds} | ' + ' | '.join(cells) + ' |')
print('\n'.join(lines))
print(f'{len(rows)} runs, {min(r["seconds"] for r in rows)}–{max(r["seconds"] for r in rows)} s each')

#!/usr/bin/env python3
"""The table of results/rl-cpu/REPORT.md from the run folders of results/rl-cpu/run.sh.

    python3 results/rl-cpu/table.py /tmp/rl/runs

One row per method and task: success of the first iteration (the untrained policy), at 10^4
episodes and at the end of training (sampled, on the training rollouts), episodes to 50%
success, the final greedy and sampled evaluations on fresh layouts, the decoder diagnostic
(centroid codes in ground-truth order) and the code search; median [25th-75th percentile] over
the RL seeds, and CPU and wall time per run (from /usr/bin/time).
"""
import json, pathlib, re, statistics, sys


def quartiles(xs):
    xs = sorted(xs)
    if len(xs) == 1:
        return xs[0], xs[0], xs[0]
    q = statistics.quantiles(xs, n=4, method="inclusive")
    return q[0], statistics.median(xs), q[2]


def fmt(xs, digits=3):
    xs = [x for x in xs if x is not None]
    if not xs:
        return "–"
    lo, mid, hi = quartiles(xs)
    return f"{mid:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def times(log):
    text = log.read_text() if log.exists() else ""
    user = re.search(r"User time \(seconds\): ([\d.]+)", text)
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): ([\d:.]+)", text)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    w = None
    if wall:
        parts = [float(p) for p in wall.group(1).split(":")]
        w = sum(p * 60 ** i for i, p in enumerate(reversed(parts)))
    return (float(user.group(1)) if user else None, w, int(rss.group(1)) / 1024 if rss else None)


def main(work):
    rows = {}
    for d in sorted(pathlib.Path(work).iterdir()):
        s = d / "summary.json"
        if not s.exists():
            continue
        m = re.match(r"(\w+)-(.+)-s(\d+)$", d.name)
        method, task, seed = m.group(1), m.group(2), int(m.group(3))
        r = json.loads(s.read_text())
        cpu, wall, rss = times(d.with_suffix(".log"))
        rows.setdefault((task, method), []).append((seed, r, cpu, wall, rss))
    print("| task | method | seeds | success at 0 | at 10⁴ | final (training) | episodes to 50% "
          "| greedy eval | sampled eval | wrong colour (sampled) | subgoals done/episode (sampled) "
          "| decisions/episode "
          "| centroid diagnostic | CPU min | wall min | peak RSS MiB |")
    print("|" + "---|" * 16)
    order = ["frozen", "forced", "cotrain", "raw"]
    for (task, method), runs in sorted(rows.items(), key=lambda kv: (kv[0][0], order.index(kv[0][1]))):
        c = [r["curve"] for _, r, *_ in runs]
        g = [r["greedy"]["stats"] for _, r, *_ in runs]
        s = [r["sampled"] for _, r, *_ in runs]
        half = [x["episodes_to_half"] for x in c]
        half = "never" if all(h is None for h in half) else fmt([h for h in half if h], 0)
        diag = [r["centroid_diagnostic"]["success_rate"] for _, r, *_ in runs if r.get("centroid_diagnostic")]
        print(f"| {task} | {method} | {','.join(str(x[0]) for x in runs)} "
              f"| {fmt([x['initial'] for x in c])} | {fmt([x['at_1e4'] for x in c])} "
              f"| {fmt([x['last'] for x in c])} | {half} "
              f"| {fmt([x['success_rate'] for x in g])} | {fmt([x['stats']['success_rate'] for x in s])} "
              f"| {fmt([x['stats'].get('wrong_colour_rate', 0) for x in s])} "
              f"| {fmt([sum(p[1] for p in x['stats']['pairs'].values()) / x['stats']['episodes'] for x in s], 2)} "
              f"| {fmt([x['decisions_per_episode'] for x in s], 2)} | {fmt(diag)} "
              f"| {fmt([x[2] / 60 for x in runs if x[2]], 1)} | {fmt([x[3] / 60 for x in runs if x[3]], 1)} "
              f"| {fmt([x[4] for x in runs if x[4]], 0)} |")
    searches = [(task, method, seed, r["code_search"]) for (task, method), runs in rows.items()
                for seed, r, *_ in runs if r.get("code_search")]
    if searches:
        print("\n| task | method | seed | codes × layouts | subgoals, random code | subgoals, best code "
              "| success, random code | layouts some code solves |")
        print("|" + "---|" * 8)
        for task, method, seed, cs in sorted(searches):
            print(f"| {task} | {method} | {seed} | {cs['codes']} × {cs['layouts']} | {cs['mean_subgoals']:.3f} "
                  f"| {cs['best_subgoals']:.3f} | {cs['mean_success']:.3f} | {cs['best_success']:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1])

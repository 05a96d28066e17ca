"""Summarise the runs of `studies/runs/issue3_runs.sh` (MLflow experiment "issue3") for the closing note.

    .venv/bin/python studies/runs/summarize_issue3.py
"""

from __future__ import annotations

from mask import schema, tracking


def main() -> None:
    client = tracking.client()
    exp = client.get_experiment_by_name("issue3")
    if exp is None:
        print("no runs yet: run studies/runs/issue3_runs.sh")
        return
    runs = sorted(tracking.search_runs(exp.experiment_id),
                  key=lambda r: (r.data.tags[schema.TAG_ENV], r.data.tags[schema.TAG_ALGO], r.data.tags[schema.TAG_SEED]))
    for r in runs:
        tags, rid = r.data.tags, r.info.run_id
        env, algo, seed = tags[schema.TAG_ENV], tags[schema.TAG_ALGO], tags[schema.TAG_SEED]
        if env == "hallway_group":
            h = tracking.metric_history(rid, schema.M_TEST_WIN_GROUP)
            if not h:
                continue
            first = next((m.step for m in h if m.value >= 1.9), None)
            last5 = [m.value for m in h[-5:]]
            print(f"{env:14s} {algo:6s} K={tags[schema.TAG_K]:3s} seed {seed} {r.info.status:8s} t_env {h[-1].step:>7d}  "
                  f"test win_group: max {max(m.value for m in h):.2f}, first >= 1.9 at "
                  f"{first if first is not None else '-'}, mean of last 5 evals {sum(last5) / len(last5):.2f}")
        else:
            ret = tracking.metric_history(rid, schema.M_TEST_RETURN)
            crashes = tracking.metric_history(rid, schema.M_TEST_CRASHES)
            reached = tracking.metric_history(rid, schema.M_TEST_REACHED)
            if not ret:
                continue
            print(f"{env:14s} {algo:6s} K={tags[schema.TAG_K]:3s} seed {seed} {r.info.status:8s} t_env {ret[-1].step:>7d}  "
                  f"final test return {ret[-1].value:.1f}, crashes/episode {crashes[-1].value:.2f}, "
                  f"cars reached {reached[-1].value:.2f}; best return {max(m.value for m in ret):.1f}")


if __name__ == "__main__":
    main()

"""Replays auto's choice among its recorded hypotheses under the agreement rank of
`AutoConfig::min_agreeing` (crates/se3et/src/auto.rs, step 5), and its reliable flag (step 6),
from the `trials.jsonl` of an `se3et eval --method auto` run. A rank of 0 is the choice without
it; against a run made without the rank it must reproduce the run's own choice and flag in every
trial, which the script checks and reports.

    python3 replay_auto_rank.py RUN/trials.jsonl 0,3
"""
import collections
import json
import math
import sys

import numpy as np

AGREEMENT_DEG, AGREEMENT_VOXELS, MIN_RELIABLE_SCORE = 5.0, 2.0, 0.6


def right(h):
    return h['rre_deg'] < 15 and h['rte_m'] < 0.3


def agree(a, b, voxel):
    a, b = np.array(a), np.array(b)
    delta = np.linalg.inv(a) @ b
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(delta[:3, :3]) - 1) / 2))))
    return angle < AGREEMENT_DEG and np.linalg.norm(a[:3, 3] - b[:3, 3]) < AGREEMENT_VOXELS * voxel


def support(hs, k, voxel):
    return [h['source'] for j, h in enumerate(hs)
            if j != k and agree(h['ref_from_src'], hs[k]['ref_from_src'], voxel)]


def choose(hs, voxel, min_agreeing):
    def rank(k):
        plausible = bool(hs[k]['plausible'])
        agreeing = plausible and 1 + len(support(hs, k, voxel)) >= min_agreeing
        return (plausible, agreeing, hs[k]['score'], -k)
    return max(range(len(hs)), key=rank)


def reliable(hs, k, voxel):
    found = [hs[k]['source']] + support(hs, k, voxel)
    both = any(s == 'fpfh' for s in found) and any(s.startswith('se3et/') for s in found)
    return bool(hs[k]['plausible']) and (both or hs[k]['score'] >= MIN_RELIABLE_SCORE)


def main(path, ranks):
    trials = collections.defaultdict(dict)
    for line in open(path):
        t = json.loads(line)
        trials[t['benchmark'], t['scene'], t['ref_id'], t['src_id'], t['trial']][t['pose']] = t
    for min_agreeing in ranks:
        c = collections.Counter()
        for (benchmark, *_), poses in trials.items():
            auto = poses.get('auto')
            if not auto or not auto.get('hypotheses'):
                continue
            hs, voxel = auto['hypotheses'], auto['voxel_size_m']
            k = choose(hs, voxel, min_agreeing)
            flag = reliable(hs, k, voxel)
            c[benchmark, 'trials'] += 1
            c[benchmark, 'right'] += right(hs[k])
            c[benchmark, 'flagged'] += flag
            c[benchmark, 'flagged right'] += flag and right(hs[k])
            c[benchmark, 'differs from the run'] += (not hs[k]['chosen']) or flag != bool(auto['reliable'])
        print(f'min_agreeing {min_agreeing}')
        for b in sorted({key[0] for key in c}):
            print(f"  {b}: right {c[b, 'right']} of {c[b, 'trials']}; reliable: {c[b, 'flagged right']} of "
                  f"{c[b, 'flagged']} flagged right; trials where choice or flag differ from the run: "
                  f"{c[b, 'differs from the run']}")


if __name__ == '__main__':
    main(sys.argv[1], [int(x) for x in sys.argv[2].split(',')] if len(sys.argv) > 2 else [0, 3])

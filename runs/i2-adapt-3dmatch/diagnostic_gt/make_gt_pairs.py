"""The labelled diagnostic's training list: every pair of the ADAPT half's 3DMatch and 3DLoMatch
lists with its true pose (gt.log), as a pair list `se3et train` reads (data.source.pair_list).

    python3 make_gt_pairs.py SCANS OUT.csv   # SCANS/<scene>/cloud_bin_N.npy, as for se3et adapt
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
LISTS = os.path.join(HERE, '../../../../shared/data/3dmatch_test_samples/benchmark_lists/gt_logs')
ADAPT = ['7-scenes-redkitchen', 'sun3d-home_at-home_at_scan1_2013_jan_1',
         'sun3d-hotel_umd-maryland_hotel1', 'sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika']


def main(scans, out):
    rows, seen = [], set()
    for benchmark in ['3DMatch', '3DLoMatch']:
        for scene in ADAPT:
            with open(os.path.join(LISTS, benchmark, scene, 'gt.log')) as f:
                lines = [l for l in f if l.strip()]
            for k in range(0, len(lines), 5):
                i, j = (int(x) for x in lines[k].split()[:2])
                if (scene, i, j) in seen:
                    continue
                seen.add((scene, i, j))
                pose = [float(x) for row in lines[k + 1:k + 5] for x in row.split()]
                paths = [os.path.join(scans, scene, f'cloud_bin_{n}.npy') for n in (i, j)]
                rows.append(','.join([scene, *paths, 'gt', '', ''] + [repr(x) for x in pose]))
    header = 'scene,ref,src,source,score,overlap,' + ','.join(
        f't{a}{b}' for a in range(4) for b in range(4))
    with open(out, 'w') as f:
        f.write(header + '\n' + '\n'.join(rows) + '\n')
    print(f'{len(rows)} pairs -> {out}')


if __name__ == '__main__':
    main(*sys.argv[1:3])

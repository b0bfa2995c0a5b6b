//! Readers for benchmark ground truth: gt.log, gt.info, gt_overlap.log and pair CSVs.

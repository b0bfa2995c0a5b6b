//! KD-tree neighbour search (kNN and radius, with neighbour caps).

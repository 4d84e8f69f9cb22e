"""Small MNIST-shaped IDX test sets the tests write themselves (the real data stays out of the repo)."""
import numpy as np

from cocol_dist.data import mnist as data


def write_mnist_test_set(directory, per_class: int, seed: int = 0, learnable: bool = False) -> str:
    """t10k-* files with `per_class` images of each digit: noise, or (learnable) noise with a bright band
    whose row depends on the class, so a few rounds suffice to learn it."""
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(10), per_class).astype(np.uint8)
    images = rng.integers(0, 60 if learnable else 255, size=(len(labels), 28, 28)).astype(np.uint8)
    if learnable:
        for i, k in enumerate(labels):
            images[i, 2 + 2 * k:4 + 2 * k, 4:24] = 255
    data.write_idx(f"{directory}/t10k-images-idx3-ubyte", images, compress=False)
    data.write_idx(f"{directory}/t10k-labels-idx1-ubyte", labels, compress=False)
    return str(directory)

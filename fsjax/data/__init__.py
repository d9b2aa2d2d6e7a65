"""Datasets: the example schema, the tfds writer, the grain reader and colour-jitter augmentation."""
from fsjax.data.augment import augment_batch, color_jitter
from fsjax.data.pipeline import DatasetInfo, batches, iterate, load_split, open_dataset
from fsjax.data.schema import features, validate_example
from fsjax.data.writer import write_dataset

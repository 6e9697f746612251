"""Import TensorFlow for data work only: quiet logs, and never let it claim an accelerator."""

import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")  # TF only decodes and resizes here; skip its oneDNN banner

import tensorflow as tf
import tensorflow_datasets as tfds

tf.config.set_visible_devices([], "GPU")
tf.get_logger().setLevel("ERROR")
tfds.disable_progress_bar()

__all__ = ["tf", "tfds"]

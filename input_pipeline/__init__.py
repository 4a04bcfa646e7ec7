"""Host-side preprocessing, TFDS builder and the grain pipeline."""

"""DatasetError, in a module of its own so that every reader of a format (polgs/dataset.py and the foreign
layouts in polgs/interop/, which the dataset writer uses for cameras.npz) raises the same error without
importing each other. `polgs.dataset.DatasetError` is this class."""


class DatasetError(ValueError):
    """A dataset on disk is missing, malformed or inconsistent; the message says what and where."""

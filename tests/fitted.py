"""A tiled fit of stacks in memory, through the whole streaming path, read back as one field."""

from pipeline.fieldstore import FieldStore
from pipeline.fitting import fit_arrays


def tiled_field(lights, images, params, store_path, **options):
    """:func:`pipeline.fitting.fit_arrays`, then the store's assembled field."""
    fit_arrays(lights, images, params, store_path, **options)
    return FieldStore.open(store_path).assemble()

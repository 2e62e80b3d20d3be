"""One interface for the light-transport models, and the registry that names them (issue 17).

A transport model is how a field represents the city's response to the sky: the
paper's per-pixel kernels (:mod:`stages.fit.transport`) or the shared smooth model
(:mod:`stages.smooth.transport`). The fit orchestration (:mod:`pipeline.fitting`), the
field store and the CLI see a model only through :class:`TransportModel`, so a third
model is one new module that subclasses it and one line in :data:`MODELS`.

A fit runs in passes over a training stack that does not fit in memory:

1. the skies, one map at a time: :meth:`TransportModel.sky_tables` keeps only what the
   model needs of them (cell integrals, texel tables, summed-area tables), for the
   training frames and for the frames the fit is scored on;
2. the city, block by block, when the model has a part shared by every pixel
   (:meth:`TransportModel.needs_image_pass`): each block's :meth:`~TransportModel.image_partial`
   is added up and :meth:`~TransportModel.shared` fits the shared part from the sum and
   from a sample of pixels;
3. the city again, block by block: :meth:`~TransportModel.fit_tile` fits every tile of
   the block and :meth:`~TransportModel.render_tile` relights it under the scored frames,
   so the training and held-out errors come out of the same pass (per frame: sums of
   squared residuals over the tiles).

Every method takes arrays and returns arrays or frozen dataclasses: nothing here reads
files. The field store stores a model's tiles (and its shared part) through the model's
own codec (:meth:`TransportModel.encode_tile`, :meth:`TransportModel.decode_tile`, ...):
named arrays whose names, dtypes and shapes the model declares and the store checks.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import numpy as np

from stages.errors import InputError
from stages.tables import MEMORY, TableSpace

#: What one stored array must be: the dtype names it may have (``("str",)``: any text) and
#: its shape, each axis a size or a letter (one letter is one size within a file).
ArraySpec = tuple[tuple[str, ...], tuple["int | str", ...]]
#: Arrays by name, and the upper bound of each letter's size.
ArraySpecs = tuple[dict[str, ArraySpec], dict[str, int]]


@dataclass(frozen=True)
class TileLayout:
    """What a model's codec knows of where a tile sits.

    Attributes
    ----------
    height, width : the tile's pixels (the whole image's for :meth:`TransportModel.assemble`).
    map_height, map_width : the lat-long maps the field is defined on.
    version : the store's format version (older versions lack some arrays).
    weights_dtype : "float32" or "float16", the store's storage precision option.
    """

    height: int
    width: int
    map_height: int
    map_width: int
    version: int
    weights_dtype: str = "float32"

    @property
    def pixels(self) -> int:
        return self.height * self.width

    @property
    def texels(self) -> int:
        return self.map_height * self.map_width


class TransportModel(ABC):
    """A light-transport model as the fit, the store and the reports see it.

    Subclasses are stateless (they are sent to Dask workers as they are); what a fit
    computes lives in the objects their methods return.
    """

    #: The name in configs (``fit.model``), on the command line (``--model``) and in stores.
    name: ClassVar[str]
    #: The frozen parameter type (its fields are the config section's keys and the CLI flags).
    params_type: ClassVar[type]
    #: Config section holding the parameters: ``fit`` or ``fit.<name>``.
    config_section: ClassVar[str]
    #: The tiles take long enough to pay for a LocalCluster when no cluster is given.
    cluster_by_default: ClassVar[bool] = False
    #: A fit can start from a previous field of the same parameters (progressive refinement).
    refines: ClassVar[bool] = False
    #: ``relume fit`` options of this model's storage that are not parameter fields.
    storage_options: ClassVar[tuple[str, ...]] = ()
    #: What to try when a fit overfits (held-out error far above the training error).
    overfit_hint: ClassVar[str] = "more training frames"
    #: Why this model's held-out error is implausibly high, when the model knows a reason of
    #: its own (the report's checks; None: the general reason).
    held_out_cause: ClassVar[str | None] = None

    def halo(self, params: Any) -> int:
        """Pixels fitted around each tile and cropped away (0: pixels are independent)."""
        return 0

    @abstractmethod
    def sky_tables(self, params: Any, train: Iterable[np.ndarray], n_train: int,
                   scored: Iterable[np.ndarray], n_scored: int, map_height: int,
                   groups: np.ndarray | None, space: TableSpace = MEMORY) -> Any:
        """What the fit keeps of the skies, from one pass over each sequence of maps.

        Parameters
        ----------
        params : the model's parameters.
        train : the ``n_train`` training maps, (h, 2h, 3) float32 finite, one at a time.
        scored : the ``n_scored`` further maps the fit is scored on (held-out frames).
        map_height : h.
        groups : (n_train,) int time block (day) of each training frame, or None.
        space : where tables that grow with the frames live (:mod:`stages.tables`): in
            memory by default; the fit's orchestration keeps them on disk.
        """

    def needs_image_pass(self, params: Any) -> bool:
        """True when the model has a part shared by every pixel, fitted from a pass over
        the images before the tiles."""
        return False

    def sample_index(self, params: Any, mask: np.ndarray, n_frames: int) -> np.ndarray:
        """(k,) int64 flat indices of the pixels whose training values :meth:`shared` needs."""
        return np.zeros(0, np.int64)

    def image_weights(self, params: Any, mask: np.ndarray, energy: np.ndarray,
                      n_frames: int) -> np.ndarray:
        """(H, W) float32 each pixel's weight in the image pass's Gram: 1 on the fitted
        pixels (the default), or a weighted sample of them where the exact Gram would cost
        too much; ``energy`` (H, W) is each pixel's sum of squared training values."""
        return np.asarray(mask, bool).astype(np.float32)

    def image_partial(self, params: Any, observations: np.ndarray, weights: np.ndarray,
                      rows: np.ndarray | None = None) -> np.ndarray:
        """One block's rows of the image pass's per-channel frame Gram.

        The image pass is defined as a Gram, so that the orchestration can keep it and, when
        frames are appended, compute only the new frames' rows and update the rest.

        Parameters
        ----------
        observations : (N, h, w, 3) float32, the block's training values.
        weights : (h, w) float32, each pixel's weight (:meth:`image_weights`; a signed
            difference of two weightings updates a kept Gram).
        rows : (n,) int frame indices, or None for all.

        Returns
        -------
        (3, n, N) float32, ``sum_j w_j B_c[rows, j] B_c[:, j]'`` over the block's pixels
        (the orchestration sums the blocks' partials in float64).
        """
        raise InputError(f"{self.name}: has no image pass")

    @abstractmethod
    def shared(self, params: Any, tables: Any, image_sum: Any, sample: np.ndarray | None,
               groups: np.ndarray | None, progress: Callable[[str], None] | None,
               init: Any = None) -> Any:
        """What every tile needs: the sky tables and, with an image pass, the shared part
        fitted from ``image_sum`` and the (n_train, 1, k, 3) ``sample`` values; ``init``
        is a previous field of the whole image to start from (models that :attr:`refines`)."""

    def resume(self, params: Any, tables: Any, store) -> Any | None:
        """What every tile needs, from the shared part an interrupted fit left in its store
        (``store.read_shared()``), or None when it has none."""
        return None

    def save_shared(self, store, shared: Any) -> None:
        """Write what a resumed fit needs of the shared part into the store
        (``store.write_shared(part)``, through :meth:`encode_shared`)."""

    @abstractmethod
    def fit_tile(self, shared: Any, observations: np.ndarray, mask: np.ndarray,
                 crop: tuple[int, int, int, int], window: tuple[int, int, int, int]) -> Any:
        """Fit one tile.

        Parameters
        ----------
        shared : what :meth:`shared` returned.
        observations : (n_train, h, w, 3) float32, the fitted window (the tile and its halo).
        mask : (h, w) bool, True = fitted.
        crop : (row0, row1, col0, col1) of the tile inside the window.
        window : (row0, row1, col0, col1) of the window in the image.

        Returns
        -------
        The tile's result for the tile alone: any object with a (th, tw) float32 ``error``
        (the per-pixel fit error), stored through :meth:`encode_tile`.
        """

    @abstractmethod
    def render_tile(self, shared: Any, result: Any, scored: bool) -> np.ndarray:
        """(F, th, tw, 3) float32 the tile relit under the training frames or, with
        ``scored``, under the scored frames."""

    # ---- the store's codec: a tile, and the shared part, as named arrays (no file I/O)
    @abstractmethod
    def tile_spec(self, layout: TileLayout) -> ArraySpecs:
        """The arrays a stored tile holds besides the store's own (``format_version``,
        ``fingerprint``, ``bounds`` and the (th, tw) float32 ``error``), and the bounds of
        their free sizes: what :meth:`encode_tile` gives and :meth:`decode_tile` takes."""

    @abstractmethod
    def encode_tile(self, result: Any, layout: TileLayout) -> dict[str, np.ndarray]:
        """A tile's result as the arrays of :meth:`tile_spec` (its ``error`` is the store's).

        Raises
        ------
        InputError
            A result that does not fit ``layout`` or holds values a store must not.
        """

    @abstractmethod
    def decode_tile(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> Any:
        """The tile's result from arrays of :meth:`tile_spec`'s names, dtypes and shapes
        (checked by the store) and the checked ``error``; the values are checked here.

        Raises
        ------
        InputError
            Values a fit cannot have written (the store names its file).
        """

    #: The tile arrays :meth:`pixel_sizes` reads (small: no tile is read whole for them).
    size_arrays: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def pixel_sizes(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> np.ndarray:
        """(th*tw,) int64 from the :attr:`size_arrays` of a tile: how much of the field each
        pixel holds, 0 for the pixels the field does not model."""

    @abstractmethod
    def assemble(self, layout: TileLayout, shared_part: Any, sizes: np.ndarray,
                 tiles: Iterable[tuple[tuple[int, int, int, int], Any]]) -> Any:
        """The whole field from every tile's result, read one at a time.

        Parameters
        ----------
        layout : the whole image's layout (its height and width are the image's).
        shared_part : what :meth:`decode_shared` gave, or None for a model without one.
        sizes : (H, W) int64, :meth:`pixel_sizes` of every tile in place.
        tiles : ``((row0, row1, col0, col1), result)`` covering the image once.
        """

    #: File name of the shared part in a store, or None for a model without one.
    shared_file: ClassVar[str | None] = None

    def shared_spec(self, layout: TileLayout) -> ArraySpecs:
        """The arrays of the shared part's file besides ``format_version`` and ``fingerprint``."""
        raise InputError(f"{self.name}: has no shared part")

    def encode_shared(self, part: Any, layout: TileLayout) -> dict[str, np.ndarray]:
        """The shared part (what :meth:`save_shared` stores) as :meth:`shared_spec`'s arrays."""
        raise InputError(f"{self.name}: has no shared part")

    def decode_shared(self, arrays: dict[str, np.ndarray], layout: TileLayout) -> Any:
        """The shared part from :meth:`shared_spec`'s arrays, its values checked
        (:class:`InputError` otherwise)."""
        raise InputError(f"{self.name}: has no shared part")

    @abstractmethod
    def fit_field(self, lights: np.ndarray, images: np.ndarray, params: Any,
                  mask: np.ndarray | None = None, groups: np.ndarray | None = None) -> Any:
        """A whole field fitted from stacks held in memory, in this process (small crops: the
        report's study; tests): (N, h, 2h, 3) float32 ``lights``, (N, H, W, 3) float32
        ``images``, (H, W) bool ``mask``, (N,) int ``groups`` (days)."""

    @abstractmethod
    def tile_counts(self, result: Any) -> dict[str, int]:
        """Counts of one tile that add up over tiles (e.g. kernels, sharp pixels)."""

    @abstractmethod
    def describe(self, shared: Any, counts: dict[str, int], fitted_pixels: int) -> dict[str, Any]:
        """The model's facts for the fit record and the CLI summary (JSON values)."""

    @abstractmethod
    def summary_line(self, facts: dict[str, Any]) -> str:
        """One line of text of :meth:`describe`'s facts."""


#: The registered models' modules and classes, the default first (imported when asked for:
#: the models' modules import this one).
_MODELS = (("stages.smooth.transport", "SmoothTransport"), ("stages.fit.transport", "KernelTransport"))
#: Model names, in :data:`_MODELS` order.
MODEL_NAMES = ("smooth", "kernels")


def models() -> dict[str, TransportModel]:
    """Every registered model by name, the default first."""
    import importlib

    found = [getattr(importlib.import_module(module), cls)() for module, cls in _MODELS]
    return {m.name: m for m in found}


def model_of(params: Any) -> TransportModel:
    """The registered model whose parameter type ``params`` is (InputError if none)."""
    found = [m for m in models().values() if isinstance(params, m.params_type)]
    if not found:
        raise InputError(f"params: no transport model takes {type(params).__name__}")
    return found[0]


def model_named(name: str) -> TransportModel:
    """The registered model called ``name``.

    Raises
    ------
    InputError
        Unknown name, listing the known ones.
    """
    known = models()
    if name not in known:
        raise InputError(f"model: unknown transport model {name!r}; expected one of "
                         f"{', '.join(known)}")
    return known[name]

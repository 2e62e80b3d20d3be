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
files (the store is passed in by the caller and used only through its tile methods).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from typing import Any, ClassVar

import numpy as np

from stages.errors import InputError
from stages.tables import MEMORY, TableSpace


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

    def image_partial(self, params: Any, observations: np.ndarray, mask: np.ndarray) -> Any:
        """One block's contribution to the image pass (summed with ``+`` over blocks)."""
        raise InputError(f"{self.name}: has no image pass")

    @abstractmethod
    def shared(self, params: Any, tables: Any, image_sum: Any, sample: np.ndarray | None,
               groups: np.ndarray | None, progress: Callable[[str], None] | None,
               init: Any = None) -> Any:
        """What every tile needs: the sky tables and, with an image pass, the shared part
        fitted from ``image_sum`` and the (n_train, 1, k, 3) ``sample`` values; ``init``
        is a previous field of the whole image to start from (models that :attr:`refines`)."""

    def resume(self, params: Any, tables: Any, store) -> Any | None:
        """The shared part of an interrupted fit from its store, or None when it has none."""
        return None

    def save_shared(self, store, shared: Any) -> None:
        """Write what a resumed fit needs of the shared part into the store."""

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
        The tile's result (what :meth:`write_tile` stores), for the tile alone.
        """

    @abstractmethod
    def render_tile(self, shared: Any, result: Any, scored: bool) -> np.ndarray:
        """(F, th, tw, 3) float32 the tile relit under the training frames or, with
        ``scored``, under the scored frames."""

    @abstractmethod
    def write_tile(self, store, key: tuple[int, int], result: Any) -> None:
        """Store one tile's result."""

    @abstractmethod
    def read_tile(self, store, key: tuple[int, int]) -> Any:
        """One stored tile's result (as :meth:`fit_tile` returned it)."""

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

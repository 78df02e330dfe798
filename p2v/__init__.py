"""The application layer: the ``p2v`` command and the jobs that join the three libraries.

Everything here may import :mod:`encoding`, :mod:`features` and
:mod:`synthetic_fmri`; nothing below imports this package (``tests/test_layers.py``
keeps it so). :mod:`.cli` is ``p2v``, collecting the subcommands of :mod:`.commands` (one module each: its
parser and its run); :mod:`.fit` the whole-study fit (``p2v fit``: :mod:`.fit.pipeline`, the joint model in
:mod:`.fit.joint`, the split over Dask in :mod:`.fit.distributed`), :mod:`.plan` and
:mod:`.sweep` the sweep plans and their runner, :mod:`.tuning` voxel tuning,
:mod:`.simulate` the synthetic presets on the embedded stimuli, :mod:`.demo`
the demo, :mod:`.weight_sets` a network's weight sets on one study, :mod:`.egomotion` the ``p2v egomotion``
commands. ``p2v import``, ``report``, ``page``, ``info`` and ``figures`` call their library's function directly.
"""


#: The application's interface is the ``p2v`` command (docs/cli.md), not Python names.
__all__: list[str] = []

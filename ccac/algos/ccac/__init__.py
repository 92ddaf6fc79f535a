"""CCAC, the paper's method, in one wing (docs/reference/ccac.md).

* ``config``: every setting of the policy and the generator, importable without torch (the
  workflow checks a grid's settings when it loads);
* ``generator``: the CVAE and classifier that produce and flag over-budget pairs, their
  losses and update step; ``generator_file``: the file they are saved in (``G.pt``);
  ``pretrain``: their pre-training stage (``ccac train-generator``);
* ``method``: the algorithm as the paper and its authors' code run it (``--algo ccac``), with
  the four points where the two differ as settings; ``stacked``: K runs of it as one;
* ``variants``: the departures from it, each a setting of ``--algo ccac_variant`` overriding
  one step of ``method``, and ``ccac_tuned``, the named combination of nine of them;
* ``diagnostics``: health figures of a trained policy from the dataset alone.

Nothing is imported here, so reading the settings does not load torch.
"""

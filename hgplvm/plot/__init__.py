"""Looking at a trained H-GPLVM: latent-space plots of any node and of the whole tree at once.

Everything here only *reads* model state (latents, kernel hyperparameters, the cached posteriors) and
returns matplotlib objects; nothing is attached to the model classes. matplotlib is imported inside the
functions, so ``import hgplvm`` stays light.

* :func:`plot_latent` -- one node's latent space: the two most relevant dimensions (smallest ARD
  lengthscales), the GP's predictive variance shaded behind the training latents, points coloured by
  label (clip, gait, ...) and each sequence drawn as a line. ``ax=None`` in, ``Axes`` out.
* :func:`plot_tree` -- one latent panel per node laid out as the tree (roots on top, leaves at the
  bottom), like the visualiser of Lawrence and Moore's H-GPLVM toolbox, plus an optional pose panel
  showing what a chosen root latent decodes to. This package knows nothing of skeletons: the caller
  passes ``pose_fn(decoded_columns (D,)) -> joints (J, 3)`` and the ``parents`` array of the joints.
* :func:`plot_objective` -- the training curve from :meth:`hgplvm.HGPLVM.fit`'s states.

Shading
-------
``shade="relative"`` (default) shows the posterior variance of the node's GP function divided by its prior
variance ``k(x, x)``: 0 where the training latents pin the function down, 1 far from all of them. It has
no units and is comparable between nodes, so the tree figure uses one colour bar for every panel.
``"variance"`` shows the posterior variance itself (in the node's standardised target units squared:
leaf columns after the model's centring and scaling, or the children's latent units); ``"precision"``
its inverse. Dimensions that are not plotted are held at the mean of the training latents.
"""

from __future__ import annotations

from .latent import LatentStyle, latent_grid_variance, plot_latent, plot_objective, relevant_dims
from .tree import PosePanel, TreeStyle, plot_tree

__all__ = ["relevant_dims", "latent_grid_variance", "plot_latent", "plot_tree", "plot_objective", "LatentStyle",
           "TreeStyle", "PosePanel"]

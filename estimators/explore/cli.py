"""``hgplvm explore MODEL [--fit FIT.npz [--joints FILE]] [--clips DIR] [--host 127.0.0.1] [--port P]``.

The argument definitions and the handler of the ``explore`` command; :mod:`estimators.cli` registers them
with one line. Dash is imported only when the command runs, so the command is listed (and says what to
install) even without the ``explore`` extra.
"""

from __future__ import annotations

import argparse
import ipaddress
import sys
import time
from typing import Any

__all__ = ["add_parser", "run", "make_explorer"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``explore`` command to the ``hgplvm`` sub-command parsers."""
    from ..cli._args import int_at_least, threads_arg

    p = subparsers.add_parser(
        "explore", help="interactive latent-space explorer in the browser (a local web app)",
        description="Serve an interactive explorer of a trained model's latent spaces on a local web page: one "
        "panel per node of the tree; click or drag to move a node's latent and see the decoded pose. Every "
        "asset is served by the app itself (works offline); binds 127.0.0.1 unless --host says otherwise.")
    p.add_argument("model", help="model file (.safetensors): a dog model from `hgplvm train`, or any HGPLVM file")
    p.add_argument("--fit", default=None, help="a fit from `hgplvm fit --out FIT.npz`: walk its latents frame by frame")
    p.add_argument("--joints", default=None, help="with --fit: the joints file that was fitted (shown beside the fit)")
    p.add_argument("--clips", default=None, help="folder of BVH clips to project into the model and walk")
    p.add_argument("--clips-every", type=int_at_least(1), default=4, help="with --clips: every k-th frame (default 4)")
    p.add_argument("--clips-max-frames", type=int_at_least(1), default=50,
                   help="with --clips: frames per clip at most (default 50; projecting takes a while)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int_at_least(0, 65535), default=8050, help="port (default 8050; 0 picks a free one)")
    p.add_argument("--grid", type=int_at_least(2, 400), default=40, help="grid points per axis of the shading (default 40)")
    p.add_argument("--threads", type=threads_arg, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    p.set_defaults(func=run)
    return p


def make_explorer(model: str, *, fit: str | None = None, joints: str | None = None, clips: str | None = None,
                  clips_every: int = 4, clips_max_frames: int = 50, grid: int = 40, progress: bool = False) -> Any:
    """The :class:`~estimators.explore.core.Explorer` of a model file with its fit and clips added."""
    from .core import Explorer, clip_sources, fit_source, load_model

    if joints is not None and fit is None:
        raise ValueError("--joints goes with --fit (the joints that the fit was made from)")
    if clips is None and (clips_every, clips_max_frames) != (4, 50):
        raise ValueError("--clips-every / --clips-max-frames go with --clips (the clips to project)")
    m, layout, info = load_model(model)
    ex = Explorer(m, layout, info=info, grid_size=grid)
    if fit is not None:
        fit_source(ex, fit, joints)
    if clips is not None:
        clip_sources(ex, clips, every=clips_every, max_frames=clips_max_frames, progress=progress)
    return ex


def run(args: argparse.Namespace) -> int:
    """Handler of ``hgplvm explore``: build the explorer, serve it until Ctrl+C."""
    import torch

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    try:
        import dash  # noqa: F401
    except ImportError:
        raise ValueError("hgplvm explore needs Dash: pip install 'hgplvm[explore]'") from None
    from .app import build_app
    from .server import AppServer

    t0 = time.perf_counter()
    ex = make_explorer(args.model, fit=args.fit, joints=args.joints, clips=args.clips, clips_every=args.clips_every,
                       clips_max_frames=args.clips_max_frames, grid=args.grid, progress=args.progress)
    app = build_app(ex)
    srv = AppServer(app, args.host, args.port, quiet=True)
    try:
        loopback = ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = args.host == "localhost"
    if not loopback:
        print(f"hgplvm explore: warning: listening on {args.host}, reachable from other machines", file=sys.stderr)
    print(f"hgplvm explore: {len(ex.order)} nodes, {ex.model.num_frames} training frames, {len(ex.sources)} "
          f"sources; ready in {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"open {srv.url} in a browser (Ctrl+C stops)", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0

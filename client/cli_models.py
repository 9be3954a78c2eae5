"""``bearloc models``: the service's model versions, which one is active, and their accuracy."""

from __future__ import annotations

import argparse
import time

from service import wire

from .cli_common import QueryClient, add_connection_arguments, run_with_client


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Connection options only."""
    add_connection_arguments(parser)


def format_models(models: wire.ModelList) -> str:
    """One line per version: active mark, version, age, parts, observations, held-out accuracy per measure."""
    if not models.models:
        return "no models yet (train one: POST /models/train)"
    lines = []
    for m in models.models:
        mark = "*" if m.active else " "
        created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m.created))
        acc = " ".join(f"{k}={100 * v:.1f}%" for k, v in sorted(m.accuracy.items())) or "-"
        lines.append(f"{mark} v{m.version:<4} {created}  {','.join(m.parts):<16} n={m.n_observations:<7} {acc}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """List once; 0 on an answer, 3 when the service cannot be reached."""

    def action(client: QueryClient) -> str:
        models = client.models()
        return models.model_dump_json() if args.json else format_models(models)

    return run_with_client("bearloc models", args, action)

"""Reading Prometheus text exposition in tests (Triton's metrics endpoint, the gateway's /metrics)."""

import urllib.request


def metrics(server) -> str:
    """The metrics text of a running :class:`~disk.triton.launcher.TritonServer`."""
    with urllib.request.urlopen(server.metrics_url, timeout=10) as r:
        return r.read().decode()


def metric(text: str, name: str, **labels) -> float:
    """The sum of the samples of ``name`` in ``text`` whose labels include ``labels``."""
    total = 0.0
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total

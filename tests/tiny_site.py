"""A tiny demo site for whole-pipeline tests: its inbox and a site config over it."""

import shutil
from pathlib import Path

import yaml

from pipeline.demo_site import write_demo_site

REPO = Path(__file__).resolve().parents[1]
#: A third of a day at 30-minute steps, 48-px sphere photos, 16x12 city frames.
DEMO = {"days": 0.3, "interval_s": 1800, "start_utc": "2026-06-20T04:00:00+00:00", "sky_size": 48,
        "sky_map_height": 8, "city_height": 12, "city_width": 16}


def write_inbox(root: Path) -> Path:
    """Write the tiny site's captures into ``root`` (seeded: the same files every time)."""
    write_demo_site(root, seed=11, **DEMO)
    return root


def site_config(folder: Path, inbox: Path, **sections) -> Path:
    """Copy ``inbox`` into ``folder`` and write ``folder/site.yaml`` over it: the demo
    config with the tiny site's sphere and a quick pairing, plus ``sections``."""
    shutil.copytree(inbox, folder / "inbox")
    config = {
        "include": str(REPO / "configs" / "demo.yaml"),
        "paths": {"inbox": "inbox", "work": "work"},
        "probe": {"latlong_height": 8, "sphere": {"centre_x": 23.5, "centre_y": 23.5, "radius": 21.6}},
        "pairing": {"n_bootstrap": 5, "search_s": [-300, 300], "step_s": 2.0},
        "demo": None,
        **sections,
    }
    path = folder / "site.yaml"
    path.write_text(yaml.safe_dump(config))
    return path

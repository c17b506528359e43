"""MkDocs hook: the results table, the reports beside it and what they link to (figures, measurement JSON, the
reading) come from ``results/``, where the campaign writes them, instead of a copy in ``docs/``."""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
KINDS = {".md", ".png", ".json", ".csv"}


def on_files(files, config):
    for path in sorted((ROOT / "results").rglob("*")):
        rel = path.relative_to(ROOT).as_posix()
        wanted = (rel in ("results/table.md", "results/diagnose.md")
                  or rel.startswith(("results/table/", "results/report/")))
        if path.is_file() and path.suffix in KINDS and wanted:
            files.append(File(rel, src_dir=str(ROOT), dest_dir=config["site_dir"],
                              use_directory_urls=config["use_directory_urls"]))
    return files

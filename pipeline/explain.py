"""`pipeline explain STAGE CLIP`: why an artifact is stale, in sentences.

Compares the newest committed manifest of (stage, clip) with the fingerprint
inputs the catalog gives now, checking the cheapest things first: params
(key by key, old -> new), backend, stage version, code, schema version, then
upstream fingerprints, following a changed upstream back to its root cause.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from pipeline.stage import ALL_CLIPS, SOURCE

if TYPE_CHECKING:
    from pipeline.api import Project


def explain(project: "Project", stage: str, clip_id: str | None, depth: int = 0) -> list[str]:
    node = project.current_node(stage, clip_id)
    pad = "  " * depth
    where = f"{stage}/{node.clip_id}"
    manifests = project.store.manifests(stage, node.clip_id)
    if any(m.get("fingerprint") == node.fingerprint for m in manifests):
        return [f"{pad}{where} is up to date (fingerprint {node.fingerprint[:12]})."]
    failure = project.store.failure(stage, node.clip_id, node.fingerprint)
    if not manifests:
        line = f"{pad}{where} is stale: its output is missing (never built at any fingerprint)."
        if failure:
            line += f" The last attempt failed: {failure['error']['type']}: {failure['error']['message']}"
        return [line]
    old = manifests[0].get("inputs", {})
    new = node.inputs
    lines = [f"{pad}{where} is stale: the newest artifact ({manifests[0]['fingerprint'][:12]}) was built from "
             f"different inputs than the current fingerprint {node.fingerprint[:12]}:"]
    pad2 = pad + "  - "
    old_params, new_params = old.get("params") or {}, new.get("params") or {}
    for key in sorted(set(old_params) | set(new_params)):
        if old_params.get(key, "<unset>") != new_params.get(key, "<unset>"):
            lines.append(f"{pad2}param {key!r} changed: {old_params.get(key, '<unset>')!r} -> "
                         f"{new_params.get(key, '<unset>')!r}")
    if old.get("backend") != new.get("backend"):
        lines.append(f"{pad2}backend changed: {old.get('backend')!r} -> {new.get('backend')!r}")
    if old.get("version") != new.get("version"):
        lines.append(f"{pad2}stage version changed: {old.get('version')!r} -> {new.get('version')!r}")
    if old.get("code") != new.get("code"):
        old_mods, new_mods = manifests[0].get("code_modules") or {}, node.code_modules or {}
        if old_mods and new_mods:
            for path in sorted(set(old_mods) | set(new_mods)):
                if path not in old_mods:
                    lines.append(f"{pad2}code: {path} is now imported")
                elif path not in new_mods:
                    lines.append(f"{pad2}code: {path} is no longer imported")
                elif old_mods[path] != new_mods[path]:
                    lines.append(f"{pad2}code: {path} changed")
        else:
            lines.append(f"{pad2}the stage's code changed")
    if old.get("schema_version") != new.get("schema_version"):
        lines.append(f"{pad2}schema version changed: {old.get('schema_version')!r} -> {new.get('schema_version')!r}")
    old_up = {(u[0], u[1]): u[2] for u in old.get("upstream", [])}
    new_up = {(u[0], u[1]): u[2] for u in new.get("upstream", [])}
    changed = [k for k in sorted(new_up) if old_up.get(k) != new_up[k]]
    added = [k for k in changed if k not in old_up]
    removed = [k for k in sorted(old_up) if k not in new_up]
    for up_stage, up_clip in [k for k in changed if k not in added][:10]:
        if up_stage == SOURCE:
            lines.append(f"{pad2}the source files of clip {up_clip} changed")
            continue
        if up_stage.startswith(SOURCE + ":"):
            lines.append(f"{pad2}the {up_stage.split(':', 1)[1]} of clip {up_clip} changed (source files)")
            continue
        lines.append(f"{pad2}upstream {up_stage}/{up_clip} changed:")
        if depth < 12:
            lines.extend(explain(project, up_stage, None if up_clip == ALL_CLIPS else up_clip, depth + 2))
    if len(changed) - len(added) > 10:
        lines.append(f"{pad2}... and {len(changed) - len(added) - 10} more upstream artifacts changed")
    if added:
        lines.append(f"{pad2}{len(added)} new upstream input(s), e.g. {'/'.join(added[0])}")
    if removed:
        lines.append(f"{pad2}{len(removed)} upstream input(s) no longer used, e.g. {'/'.join(removed[0])}")
    if len(lines) == 1:
        lines.append(f"{pad2}inputs differ in a way not listed above (fingerprint algorithm changed?)")
    return lines

"""Which ostium chords the simulator's shaft can take on each task's route: the chord at every
fork into a narrower branch on the full route, and on the route cut just past the fork (the
first path through a fork, as the wire enters the branch a few steps at a time, decides the
chord for the episode: see :class:`vp3d.sim.track.OstiumChords`).

    .venv/bin/python experiments/chord_check.py
"""

from __future__ import annotations

from vp3d.phantoms import default_phantom
from vp3d.sim.params import PhysicsParams
from vp3d.sim.track import OstiumChords

CUTS = (1, 2, 3, 5, 8)   # nodes past the fork where the first path ends


def main() -> None:
    phantom, margin = default_phantom(), PhysicsParams().chord_margin_mm
    tree = phantom.tree
    forks = {int(n) for n in tree.bifurcations}
    print("task | fork | chord (nodes back, ahead) on the full route | "
          + " | ".join(f"route cut {c} past" for c in CUTS))
    for task in sorted(phantom.tasks):
        target_mm = phantom.target_mm(phantom.task(task).target)
        route = tree.path(tree.root, tree.nearest_node(target_mm))
        for i in range(1, len(route) - 1):
            node = int(route[i])
            if node not in forks or tree.radii_mm[route[i + 1]] > 0.8 * tree.radii_mm[node]:
                continue
            full = OstiumChords(tree, margin)._chord(route, i)
            cut = [OstiumChords(tree, margin)._chord(route[:i + c + 1], i) for c in CUTS]
            print(f"{task} | {node} | {full} | " + " | ".join(str(x) for x in cut))


if __name__ == "__main__":
    main()

"""py4dgeo's M3C2 on two epochs and given core points, for tests/m3c2.rs to compare against.

usage: m3c2_py4dgeo.py REF.laz CMP.laz CORE.xyz OUT.csv NORMAL_RADIUS CYL_RADIUS MAX_DISTANCE

Writes OUT.csv with one row per core point, in CORE's order: distance_m, lod95_m, n1, n2
(empty where py4dgeo gives NaN). Registration error 0: py4dgeo adds it inside the 1.96 factor.
"""
import sys

import numpy as np
import py4dgeo


def main():
    ref, cmp_, core, out = sys.argv[1:5]
    normal_radius, cyl_radius, max_distance = map(float, sys.argv[5:8])
    epoch1, epoch2 = py4dgeo.read_from_las(ref, cmp_)
    corepoints = np.loadtxt(core, ndmin=2)
    m3c2 = py4dgeo.M3C2(
        epochs=(epoch1, epoch2),
        corepoints=corepoints,
        normal_radii=(normal_radius,),
        cyl_radius=cyl_radius,
        max_distance=max_distance,
        registration_error=0.0,
    )
    distances, uncertainties = m3c2.run()
    with open(out, "w") as f:
        f.write("distance_m,lod95_m,n1,n2\n")
        for d, u in zip(distances, uncertainties):
            cell = lambda v: "" if not np.isfinite(v) else f"{v:.9f}"
            f.write(
                f"{cell(d)},{cell(u['lodetection'])},{u['num_samples1']},{u['num_samples2']}\n"
            )


if __name__ == "__main__":
    main()

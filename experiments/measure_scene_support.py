"""How the synthetic patients rest on the mattress: the trunk's support gap per lying class
(`data_synth.scene_support`).

    python experiments/measure_scene_support.py --n 512 --out out/scene_support   # --lab danaLab

Writes `support.json` (per lying class: median, 90th percentile, the fractions above 3 and 10 cm,
the lowest body part when the trunk floats) and `scenes.csv` (one row a scene).
"""

import sys

from data_synth.scene_support import main

if __name__ == "__main__":
    sys.exit(main())

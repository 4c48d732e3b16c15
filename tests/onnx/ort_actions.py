"""onnxruntime's actions for recorded observations: argv[1] the ONNX file, stdin a JSON list of
observation rows; stdout a JSON object with the action rows (and log_std when the file has it)."""
import json
import sys

import numpy as np
import onnxruntime as ort

session = ort.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
obs = np.asarray(json.load(sys.stdin), dtype=np.float32)
names = [o.name for o in session.get_outputs()]
outputs = dict(zip(names, session.run(names, {"obs": obs})))
print(json.dumps({k: v.astype(np.float64).tolist() for k, v in outputs.items()}))

"""The device choice of blender_scripts/devices.py, in plain Python (no bpy),
against the device list a real Blender reported (TGV_FOUND_DEVICES, JSON,
given by tests/remote.rs) plus GPUs this machine does not have."""

import json
import os
import sys
import unittest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "blender_scripts"))

import devices  # noqa: E402

FOUND = json.loads(os.environ.get("TGV_FOUND_DEVICES", "[]"))


class Choose(unittest.TestCase):
    def test_the_cpu_needs_no_device(self):
        self.assertEqual(devices.choose("CPU", FOUND), [])

    def test_a_gpu_of_the_type_is_chosen_and_only_that_type(self):
        cuda = {"type": "CUDA", "name": "NVIDIA H100", "id": "CUDA_NVIDIA H100_0000:01:00"}
        hip = {"type": "HIP", "name": "AMD MI300", "id": "HIP_AMD_0"}
        self.assertEqual(devices.choose("CUDA", FOUND + [cuda, hip]), [cuda])
        self.assertEqual(devices.choose("HIP", FOUND + [cuda, hip]), [hip])

    def test_a_missing_gpu_is_an_error_naming_what_was_found(self):
        if any(d["type"] == "CUDA" for d in FOUND):
            self.skipTest("this machine has a CUDA device")
        with self.assertRaises(ValueError) as caught:
            devices.choose("CUDA", FOUND)
        message = str(caught.exception)
        self.assertIn("no CUDA device", message)
        for d in FOUND:
            self.assertIn(d["name"], message)

    def test_an_unknown_type_is_refused(self):
        with self.assertRaises(ValueError) as caught:
            devices.choose("TPU", FOUND)
        self.assertIn("unknown render device 'TPU'", str(caught.exception))

    def test_blender_reported_its_cpu(self):
        self.assertTrue(FOUND, "TGV_FOUND_DEVICES is empty")
        self.assertEqual(FOUND[0]["type"], "CPU")


if __name__ == "__main__":
    unittest.main()

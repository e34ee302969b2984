import unittest

import numpy as np
from pydrake.geometry import Meshcat, Sphere
from pydrake.math import RigidTransform

from handover.sim import replay_html as rh


class TestMsgpack(unittest.TestCase):
    def test_decodes_the_types_meshcat_writes(self):
        # Hand-packed: {"a": [1, -3, 300, 1.5, true, null, "xy"], "b": bin(2), "c": ext}
        buf = bytes([0x83, 0xA1, ord("a"), 0x97, 0x01, 0xFD, 0xCD, 0x01, 0x2C,
                     0xCB]) + np.array([1.5], ">f8").tobytes() + bytes(
            [0xC3, 0xC0, 0xA2, ord("x"), ord("y"),
             0xA1, ord("b"), 0xC4, 0x02, 0x07, 0x08,
             0xA1, ord("c"), 0xD5, 0x17, 0x0A, 0x0B])
        dut = rh.msgpack_unpack(buf)
        self.assertEqual(dut, {"a": [1, -3, 300, 1.5, True, None, "xy"], "b": b"\x07\x08",
                               "c": rh.MsgpackExt(0x17, b"\x0a\x0b")})
        with self.assertRaises(ValueError):
            rh.msgpack_unpack(buf + b"\x00")

    def test_a_page_without_recording(self):
        meshcat = Meshcat()
        meshcat.SetObject("/drake/a", Sphere(0.1))
        html = meshcat.StaticHtml()
        self.assertEqual([c["path"] for c in rh.static_html_commands(html)
                          if c["type"] == "set_object"], ["/drake/a"])
        with self.assertRaisesRegex(ValueError, "no recording"):
            rh.recorded_tracks(html)



class TestRecordedTracks(unittest.TestCase):
    def test_keys_at_the_frames_of_their_times(self):
        meshcat = Meshcat()
        meshcat.SetObject("/drake/a", Sphere(0.1))
        meshcat.StartRecording(10.0)
        meshcat.SetTransform("/drake/a", RigidTransform([1.0, 2.0, 3.0]), 0.25)
        meshcat.SetTransform("/drake/a", RigidTransform([4.0, 5.0, 6.0]), 0.11)
        meshcat.SetProperty("/drake/a", "visible", False, 0.5)
        meshcat.StopRecording()
        meshcat.PublishRecording()
        dut = rh.recorded_tracks(meshcat.StaticHtml())
        self.assertEqual(dut.fps, 10.0)
        # Frame floor(t · fps), keys sorted by frame.
        self.assertEqual([f for f, _ in dut.keys("/drake/a", "position")], [1, 2])
        np.testing.assert_allclose(dut.value_at("/drake/a", "position", 0.25), [1, 2, 3])
        np.testing.assert_allclose(dut.value_at("/drake/a", "position", 0.19), [4, 5, 6])
        self.assertIs(dut.value_at("/drake/a", "visible", 0.5), False)
        with self.assertRaises(KeyError):
            dut.value_at("/drake/a", "position", 0.35)
        self.assertEqual(dut.keys("/drake/b", "position"), [])


if __name__ == "__main__":
    unittest.main()

"""`handover.workers.ServiceWorker`: requests answered in a worker process,
and in this process once the worker is gone."""

import os
import pickle
import unittest

import numpy as np

from handover import workers

#: A pure service of bytes built from a picklable setup, in any process:
#: operator.methodcaller("upper")(request) is request.upper().
FACTORY, SETUP = "operator:methodcaller", "upper"


class TestServiceWorker(unittest.TestCase):
    def setUp(self):
        self.worker = workers.ServiceWorker("test worker", FACTORY, SETUP, spin_s=0.001)
        self.addCleanup(self.worker.close)

    def test_answers_in_the_worker_in_order(self):
        self.worker.start()
        requests = [b"first", b"second", b"third"]
        for r in requests:
            self.worker.submit(r)
            self.assertTrue(self.worker.has(r))
        # Read out of order: each reply is its own request's.
        self.assertEqual(self.worker.result(b"third"), b"THIRD")
        self.assertEqual(self.worker.result(b"first"), b"FIRST")
        self.assertEqual(self.worker.result(b"second"), b"SECOND")
        self.assertEqual(self.worker.answered, 3)
        self.assertFalse(self.worker.has(b"never sent"))
        # Not submitted: sent, then waited for.
        self.assertEqual(self.worker.result(b"late"), b"LATE")
        self.assertGreater(self.worker.cpu_seconds(), 0.0)
        self.assertTrue(self.worker.in_worker)

    def test_a_dead_worker_is_replaced_by_this_process(self):
        self.worker.start()
        self.assertEqual(self.worker.result(b"before"), b"BEFORE")
        with self.assertLogs("handover.workers", "ERROR") as said:
            self.worker._process.kill()
            self.worker._process.wait()
            self.assertEqual(self.worker.result(b"unanswered"), b"UNANSWERED")
        self.assertIn("test worker", said.output[0])
        self.assertIn("computing in this process", said.output[0])
        self.assertFalse(self.worker.in_worker)
        self.assertFalse(self.worker.ready())
        self.assertEqual(self.worker.result(b"after"), b"AFTER")

    def test_a_worker_that_cannot_start_is_replaced(self):
        worker = workers.ServiceWorker("broken worker", FACTORY, 42)  # not a name
        self.addCleanup(worker.close)
        with self.assertLogs("handover.workers", "ERROR") as said:
            with self.assertRaises(TypeError):  # the service cannot be built here either
                worker.start()
        self.assertIn("could not start", said.output[0])



class TestSharedSlots(unittest.TestCase):
    def test_a_pickled_copy_maps_the_same_slots_and_the_creator_removes_them(self):
        """What a worker writes into its copy's slot (the copy is what it
        unpickles), the creator reads; closing the copy keeps the file,
        closing the creator removes it."""
        slots = workers.SharedSlots(10, slots=2)
        copy = pickle.loads(pickle.dumps(slots))
        self.assertEqual((copy.path, copy.slot_values, copy.slots), (slots.path, 10, 2))
        copy.slot(1)[:] = np.arange(10.0)
        np.testing.assert_array_equal(slots.slot(1), np.arange(10.0))
        np.testing.assert_array_equal(slots.slot(0), np.zeros(10))
        copy.close()
        self.assertTrue(os.path.exists(slots.path))
        slots.close()
        self.assertFalse(os.path.exists(slots.path))

if __name__ == "__main__":
    unittest.main()

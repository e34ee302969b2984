"""`handover.workers.ServiceWorker`: requests answered in a worker process,
and in this process once the worker is gone."""

import unittest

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


if __name__ == "__main__":
    unittest.main()

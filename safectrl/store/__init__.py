"""The result store: a run's folder and its files, written atomically, sealed and verified
(:mod:`~safectrl.store.sealing`), a failed run's record (:mod:`~safectrl.store.failures`),
held by one process at a time (:mod:`~safectrl.store.locking`),
resumed after a stop (:mod:`~safectrl.store.resume`), and the provenance a run records
(:mod:`~safectrl.store.provenance`). It knows folders and files, not methods: the layer below
:mod:`safectrl.experiments`, which decides what a run is."""

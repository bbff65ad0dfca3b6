"""The lab tooling, which tests a stack from outside: fault injection (``ballplate run --fault``) and the
malformed-message flood (:mod:`.faults`), network namespaces with packet loss (:mod:`.netns`, :mod:`.netns_run`),
the delay proxy (:mod:`.delay_proxy`) and the benchmarks (:mod:`.bench`). No process of a run's stack (robot,
servo, high level, router) imports it; the launcher uses :mod:`.faults` to inject a run's faults and to gather
every process's rejection counters."""

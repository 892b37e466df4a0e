"""Benchmark: design + check of the paper example, design of N generated followers."""
import time
t0 = time.perf_counter()
from poscon.shared.theory.checks import run_checks
from poscon.shared.theory.design import design_scenario, resolve_design
from poscon.shared.theory.generate import generate_scenario
from poscon.shared.model.load import load_scenario
t1 = time.perf_counter()
sc = load_scenario("paper-repaired"); d = design_scenario(sc); r = run_checks(sc)
t2 = time.perf_counter()
sc = load_scenario("paper"); rp = run_checks(sc); resolve_design(sc)
t3 = time.perf_counter()
print(f"imports {t1-t0:.2f} s; paper-repaired design+check {t2-t1:.3f} s (ok={r.ok}); paper check+resolve {t3-t2:.3f} s")
for n in (1000, 10000):
    t = time.perf_counter(); g = generate_scenario(n, seed=1); t4 = time.perf_counter()
    d = design_scenario(g); t5 = time.perf_counter()
    print(f"N={n}: generate {t4-t:.2f} s, design {t5-t4:.2f} s ({len({f.A.tobytes()+f.B.tobytes()+f.C.tobytes() for f in g.followers})} distinct models)")
t = time.perf_counter(); g = generate_scenario(1000, seed=2); rc = run_checks(g); print(f"N=1000 check: {time.perf_counter()-t:.2f} s ok={rc.ok}")

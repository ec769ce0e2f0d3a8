from my_system import DuffingOscillator, VibrationAndEffort  # this file's directory is on sys.path

import tsopt

system = DuffingOscillator()  # constants m, k, alpha, x0; design variables c (structural), g (control)
criterion = VibrationAndEffort(weight=0.1)
print(tsopt.simulate(system, criterion).path)  # backend='numba', note='': the compiled path
for concept in ["controller", "structural", "global"]:
    space = tsopt.DesignSpace.for_concept(system, concept)
    problem = tsopt.DesignProblem(system, criterion, space, name=concept)
    result = tsopt.LBFGSB().minimize(problem)
    print(concept, result.params, f"psi {result.psi_initial:.4f} -> {result.psi:.4f}", result.paths[0]["backend"])

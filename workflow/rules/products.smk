# Combine both sides with the POS: trajectories at the POS epochs, baseline at the pulse times.


rule write_trajectories:
    input:
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        sbet=INPUTS["sbet"],
    output:
        OUT / "trajectories.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "write_trajectories.log",
    benchmark:
        OUT / "benchmarks" / "write_trajectories.tsv"
    script:
        "../scripts/write_trajectories.py"


rule write_baseline:
    input:
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
    output:
        OUT / "baseline.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "write_baseline.log",
    benchmark:
        OUT / "benchmarks" / "write_baseline.tsv"
    script:
        "../scripts/write_baseline.py"

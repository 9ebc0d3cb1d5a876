# Combine both sides with the POS: trajectories at the POS epochs, baseline at the pulse times.
# One job writes both products, so a failure of either (disk full, bad input) leaves neither:
# Snakemake removes every output of a failed job (docs/faults.md).


rule write_products:
    input:
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
        inputs=WORK / "inputs.h5",
    output:
        baseline=OUT / "baseline.h5",
        trajectories=OUT / "trajectories.h5",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "write_products.log",
    benchmark:
        OUT / "benchmarks" / "write_products.tsv"
    script:
        "../scripts/write_products.py"

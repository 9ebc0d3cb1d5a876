# Combine both sides with the POS: trajectories at the POS epochs, baseline at the pulse times.
# One job writes both products, so a failure of either (disk full, bad input) leaves neither:
# Snakemake removes every output of a failed job (docs/faults.md).


rule hash_inputs:
    # SHA-256 of the small input files (config, calibration, SBET, pulses, bag metadata) for the
    # provenance (ICD section 5); the recording's data files are hashed by a job each
    input:
        files=PLAN.small_input_files,
        inputs=WORK / "inputs.h5",
    output:
        WORK / "hashes" / "inputs.json",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "hash_inputs.log",
    benchmark:
        OUT / "benchmarks" / "hash_inputs.tsv"
    script:
        "../scripts/hash_inputs.py"


rule hash_bag_file:
    # SHA-256 (and the MCAP chunk CRCs) of one data file of the recording: reads every byte of
    # it once, alongside the measurement; one job per file, so split recordings hash in parallel
    input:
        file=lambda wc: PLAN.bag_data_files[int(wc.i)],
        inputs=WORK / "inputs.h5",
    output:
        WORK / "hashes" / "bag_{i}.json",
    params:
        plan=PLAN.as_params(),
    log:
        OUT / "logs" / "hash_bag_file_{i}.log",
    benchmark:
        OUT / "benchmarks" / "hash_bag_file_{i}.tsv"
    wildcard_constraints:
        i=r"\d+",
    script:
        "../scripts/hash_bag_file.py"


rule write_products:
    input:
        hashes=HASHES,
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

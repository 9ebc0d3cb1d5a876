# Combine both sides with the POS: trajectories at the POS epochs, baseline at the pulse times.
# One job writes both products, so a failure of either (disk full, bad input) leaves neither;
# they are written into work/publish/ and put in place by publish_products only when both are
# complete, so an interrupted or failed rerun keeps the last good products (docs/faults.md).


rule hash_inputs:
    # SHA-256 of the small input files (config, calibration, SBET, pulses, bag metadata) for the
    # provenance (ICD section 5); the recording's data files are hashed by a job each
    input:
        files=PLAN.small_input_files,
        inputs=WORK / "inputs.h5",
    output:
        hashes=WORK / "hashes" / "inputs.json",
    params:
        run_json=RUN_JSON,
        uses=uses("hash_inputs"),
        code=code_of("hash_inputs"),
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
        hashes=WORK / "hashes" / "bag_{i}.json",
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("hash_bag_file", index=int(wc.i)),
        code=code_of("hash_bag_file"),
    log:
        OUT / "logs" / "hash_bag_file_{i}.log",
    benchmark:
        OUT / "benchmarks" / "hash_bag_file_{i}.tsv"
    # first: the longest job (job order: the head of measure.smk)
    priority: 3
    wildcard_constraints:
        i=r"\d+",
    script:
        "../scripts/hash_bag_file.py"


rule write_products:
    input:
        hashes=HASHES,
        ant1=WORK / "ant1" / "frames.h5",
        ant2=WORK / "ant2" / "frames.h5",
        motion=MOTION,
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
        inputs=WORK / "inputs.h5",
    output:
        # not the products themselves: Snakemake deletes a job's outputs before it starts, and
        # the last good products must stay until both new ones are complete (publish_products)
        baseline=WORK / "publish" / "baseline.h5",
        trajectories=WORK / "publish" / "trajectories.h5",
        done=WORK / "publish" / "products.json",
    params:
        run_json=RUN_JSON,
        uses=uses("write_products"),
        code=code_of("write_products"),
    log:
        OUT / "logs" / "write_products.log",
    benchmark:
        OUT / "benchmarks" / "write_products.tsv"
    script:
        "../scripts/write_products.py"


localrules:
    publish_products,


rule publish_products:
    # both complete products into output_dir: hard links renamed into place (milliseconds), in
    # the main Snakemake process (also with the SLURM executor). The input is the list that
    # write_products writes last, not the products: a hard link shares its source's time, and
    # Snakemake touches the outputs when the job ends (pipeline.workflow.steps.publish_products)
    input:
        done=WORK / "publish" / "products.json",
    output:
        baseline=OUT / "baseline.h5",
        trajectories=OUT / "trajectories.h5",
    log:
        OUT / "logs" / "publish_products.log",
    run:
        from pipeline.workflow.steps import publish_products

        publish_products.run(None, input, output, wildcards, log[0])

# Check the SBET and pulses first. Per side: decode ranges and estimate the nominal pose, measure the frames of each time chunk (LED centres, correspondence,
# resection with the range), gather the chunks and chain them to the body frame, and (processing.estimator: smoother,
# the default) smooth the side's motion over the whole flight.

# Job order (Snakemake's `priority`, higher first among the jobs that can start): the bag files'
# hashes (and the decompressing copies) first, since each reads a whole file and is the longest job;
# then each side's nominal pose, then the chunks' measurement, then the rest. A side's chain (and
# smoothing) then waits for a free core while the other side is still measured, instead of
# holding up that side's measurement: on 2 cores with one hash job it runs when the hash ends
# (the 30 s bench flight: 26.6 -> 25.7 s with the smoother, 24.0 -> 23.6 s per frame).

SMOOTHER = FLIGHT.processing.estimator == "smoother"
# the motion files write_products reads (none with processing.estimator: per_frame)
MOTION = [WORK / s / "motion.h5" for s in SIDES] if SMOOTHER else []


rule check_inputs:
    # SBET and pulses read completely before any long job; every job depends on this one
    input:
        sbet=INPUTS["sbet"],
        pulses=INPUTS["pulses"],
    output:
        inputs=WORK / "inputs.h5",
    params:
        run_json=RUN_JSON,
        uses=uses("check_inputs"),
        code=code_of("check_inputs"),
    log:
        OUT / "logs" / "check_inputs.log",
    benchmark:
        OUT / "benchmarks" / "check_inputs.tsv"
    script:
        "../scripts/check_inputs.py"


rule unpack_bag:
    # a ROS 1 part with bz2/lz4 chunks (rosbag compress): hashed, then decompressed once into an
    # uncompressed copy that every reading job maps zero-copy; deleted when they are done
    input:
        bag=lambda wc: FLIGHT.bags[int(wc.part)],
        inputs=WORK / "inputs.h5",
    output:
        unpacked=temp(WORK / "unpacked" / "part_{part}.bag"),
        hash=WORK / "hashes" / "part_{part}.json",
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("unpack_bag", index=int(wc.part)),
        code=code_of("unpack_bag"),
    log:
        OUT / "logs" / "unpack_bag_{part}.log",
    benchmark:
        OUT / "benchmarks" / "unpack_bag_{part}.tsv"
    # first (job order: the head of measure.smk)
    priority: 3
    wildcard_constraints:
        part=r"\d+",
    script:
        "../scripts/unpack_bag.py"


rule estimate_nominal:
    # first the side's laser readings (step decode_ranges: ranges.h5), then its nominal pose from
    # frames sampled across the flight; one job, not two: a job start (~0.6 s) less per side on
    # the DAG's critical path
    input:
        bags=READ_BAG_FILES,
        inputs=WORK / "inputs.h5",
    output:
        ranges=WORK / "{side}" / "ranges.h5",
        nominal=WORK / "{side}" / "nominal.h5",
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("estimate_nominal", side=wc.side),
        code=code_of("estimate_nominal"),
    log:
        OUT / "logs" / "estimate_nominal_{side}.log",
    benchmark:
        OUT / "benchmarks" / "estimate_nominal_{side}.tsv"
    # job order: the head of measure.smk
    priority: 2
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/estimate_nominal.py"


rule measure_frames:
    input:
        bags=READ_BAG_FILES,
        ranges=WORK / "{side}" / "ranges.h5",
        nominal=WORK / "{side}" / "nominal.h5",
    output:
        frames=WORK / "{side}" / "chunk_{chunk}.h5",
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("measure_frames", side=wc.side, index=int(wc.chunk)),
        code=code_of("measure_frames"),
    log:
        OUT / "logs" / "measure_frames_{side}_{chunk}.log",
    benchmark:
        OUT / "benchmarks" / "measure_frames_{side}_{chunk}.tsv"
    # job order: the head of measure.smk
    priority: 1
    wildcard_constraints:
        side="ant[12]",
        chunk=r"\d+",
    resources:
        mem_mb=2000,
        runtime=60,
    script:
        "../scripts/measure_frames.py"


rule chain_frames:
    # with processing.estimator: smoother the same job then fits and smooths the side's motion from
    # frames.h5 and every laser reading, never the images (motion.h5, docs/solver.md): after the
    # chunks, so chunked and unchunked runs give the same bytes; in this job rather than one of its
    # own, which would add a job start (~0.6 s) per side to the DAG's critical path
    input:
        chunks=expand(WORK / "{{side}}" / "chunk_{chunk}.h5", chunk=CHUNKS),
        **({"ranges": WORK / "{side}" / "ranges.h5"} if SMOOTHER else {}),
    output:
        frames=WORK / "{side}" / "frames.h5",
        **({"motion": WORK / "{side}" / "motion.h5"} if SMOOTHER else {}),
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("chain_frames", side=wc.side),
        code=code_of("chain_frames"),
    log:
        OUT / "logs" / "chain_frames_{side}.log",
    benchmark:
        OUT / "benchmarks" / "chain_frames_{side}.tsv"
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/chain_frames.py"

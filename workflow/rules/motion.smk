# processing.estimator: smoother (the default): each side's motion over the whole flight, from its
# gathered frames (frames.h5) and every laser reading (ranges.h5), after the chunks; the products
# sample it (docs/solver.md). With processing.estimator: per_frame no job of this rule runs.


rule smooth_motion:
    input:
        frames=WORK / "{side}" / "frames.h5",
        ranges=WORK / "{side}" / "ranges.h5",
    output:
        motion=WORK / "{side}" / "motion.h5",
    params:
        run_json=RUN_JSON,
        uses=lambda wc: uses("smooth_motion", side=wc.side),
        code=code_of("smooth_motion"),
    log:
        OUT / "logs" / "smooth_motion_{side}.log",
    benchmark:
        OUT / "benchmarks" / "smooth_motion_{side}.tsv"
    wildcard_constraints:
        side="ant[12]",
    script:
        "../scripts/smooth_motion.py"


# the motion files write_products reads (none with processing.estimator: per_frame)
MOTION = [WORK / s / "motion.h5" for s in SIDES] if FLIGHT.processing.estimator == "smoother" else []

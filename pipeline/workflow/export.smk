# Rules of the export stage (game-ready GLBs; contract in pipeline/export/README.md).
#   export_head : per scan: the stabilized head + baked texture + ICT's interior fitted to it +
#                 ICT's 53 expressions by deformation transfer -> {OUT}/export/{scan}/head.glb and
#                 status.json (the record; validator summary in metrics.validator)
# A scan whose stabilize failed records ok: false (upstream failed) and the build goes on; a failed
# texture only leaves the head untextured.
EXPORT_CFG = config.get("export", {})

if has_rule("stabilize") and has_rule("texture"):

    rule export_head:
        input:
            stabilized=os.path.join(OUT, "stabilize", "{scan}", "status.json"),
            texture=os.path.join(OUT, "texture", "{scan}", "status.json"),
        output:
            os.path.join(OUT, "export", "{scan}", "status.json"),
        params:
            out=lambda wc: os.path.join(OUT, "export", wc.scan),
            method=EXPORT_CFG.get("transfer", "deformation"),
            validate="" if EXPORT_CFG.get("validate", True) else "--no-validate",
        log:
            os.path.join(LOGS, "export_head", "{scan}.log"),
        shell:
            "scan3dmm export-head {input.stabilized} --texture {input.texture} --method {params.method} "
            "{params.validate} --out {params.out} --record-failure > {log} 2>&1"

    ALL_TARGETS.extend(expand(os.path.join(OUT, "export", "{scan}", "status.json"), scan=SCANS))


# Engine export of each group's model (moved here from model.smk: it needs the measurement binding):
#   export_model: {MODELS_DIR}/{group}/model.glb (+ model.measurements.json), one morph target per
#                 eigenvector (+1 sigma, exact blended shape per mode) and per selected measurement and
#                 edit mode (the linear edit per unit; pipeline/export/model_glb.py)
#                 -> {OUT}/model/{group}/export/status.json (the record; slider errors, validator summary)
if has_rule("build_model"):

    rule export_model:
        wildcard_constraints:
            group="[^/]+",
        input:
            model=f"{OUT}/model/{{group}}/status.json",
            binding=(f"{OUT}/measure/{{group}}/status.json" if has_rule("bind_measurements") else []),
        output:
            status=f"{OUT}/model/{{group}}/export/status.json",
        params:
            binding=lambda wc, input: f"--binding {input.binding}" if input.binding else "",
        log:
            f"{LOGS}/export_model/{{group}}.log",
        shell:
            "scan3dmm export-model {input.model} {params.binding} --glb {MODELS_DIR}/{wildcards.group}/model.glb "
            "--out {OUT}/model/{wildcards.group}/export --record-failure > {log} 2>&1"

    ALL_TARGETS.extend(f"{OUT}/model/{g}/export/status.json" for g in MODEL_GROUPS)

"""Source kinds (`hdd`, `synth`, `videos`) and the shared video/annotation code.

Modules: video (probe, sampling rule, streaming decode), clips (cutting
sessions into clips, ids, identities), annotations (HDD events, EAF, risk
boxes), labels_table (`videos` labels), hdd / synth / videos (the kinds),
cli (`pipeline stats`), errors.
"""

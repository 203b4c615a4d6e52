"""`geodt study`: plan and launch collection, training, evaluation and reports from one YAML file.

`study.spec` reads and checks the study file, `study.plan` lists its pieces with the hash of
what makes each one (`study.build` builds each kind of piece, `study.kinds` is the table of
kinds: builder, runner, outputs, rates), `study.pieces` runs one piece and records it
(`study.commands` runs its command), `study.launch` runs the missing pieces (in order, in a
pool of processes, or as Ray tasks) and `study.status` describes where a study stands. The
file format and the commands: docs/study.md.
"""

"""The fleet's material table: what each robot's wheels felt, shared.

* :mod:`service.fleet.wire`: the report a robot publishes on
  ``<prefix>/fleet/evidence/<robot>`` (its whole evidence per material, so a
  receiver replaces, never adds: nothing is counted twice);
* :mod:`service.fleet.table`: the durable table (SQLite) the cloud side keeps;
* :mod:`service.fleet.node`: ``travmap fleet``, the node that fills the table
  from the reports and answers ``<prefix>/fleet/table`` for robots that join;
* :mod:`service.fleet.link`: the robot's side: publish its own evidence,
  merge the others' into its friction cache.
"""

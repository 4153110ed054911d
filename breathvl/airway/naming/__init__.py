"""Anatomical names for a centerline tree: :func:`name_tree`.

Names (SPEC.md): Trachea; RMB, LMB; lobar RUL, RIB, RML, RLL, LUL, LLB (lingula),
LLL; segmental RB1-RB10, LB1+2, LB3, LB4, LB5, LB6, LB8, LB9, LB10; common trunks
of several of them named by their members (``RB9+10``, ``RB7+8+9+10``,
``LB1+2+3``, ``RML+RLL``); everything else by hierarchy under its nearest named
ancestor (``RB1.a``, ``RB1.a.1``; an extra child of a lobar branch ``RLL.a``).

Rules, in order:

1. Clean-up (:mod:`.graph`): a short leaf on the side of a branch (shorter than
   1.5 x the branch's distal radius, its sibling carrying on) is a skeleton spur and
   is dropped. A node left with one child (a degree-2 node) is resolved by the
   match: the child either continues the branch (merged in the output) or is a
   branch of its own beside a missing one.
2. Orientation (:mod:`.orientation`): declared (the argument, else the tree's own
   field) or inferred: superior from the trachea's chord; left-right from the main
   bronchi (the right one steeper, shorter, wider); front-back and the whole pattern
   from how well the tree fits the template in each candidate frame (RAS, LPS and
   their left-right mirrors). A declared orientation the anatomy contradicts, a
   mirrored anatomy, a trachea not along -z: all said in ``warnings``.
3. Match (:mod:`.matching`), top down in RAS, exact per level and recursive: each
   child of a named branch gets one template name (or a set: a common trunk, or
   nothing: an extra child) so that the whole tree's direction agreement is
   maximal. Priors (:mod:`.template`): the nominal anatomy of
   :mod:`breathvl.airway.anatomy` blended with the typical vectors of the LiquidFun
   classification schema; the standard topology says which names a branch's
   children may carry; variants (a name with no branch of its own: RMB -> RUL,
   RML, RLL; a name one level up: RB6 from RIB) cost a penalty and are reported.
4. Confidence of a name: ``tanh(margin / 0.75)``, the margin being the best total
   score minus the best total score in which that branch carries another label
   (score units: 3 per unit of cosine), capped by its parent's confidence; a
   hierarchical name inherits its parent's. Listed in ``ambiguous`` with the
   reason: a label below 0.5 (with the runner-up), a missing name, an extra child,
   a variant. The branch keeps its best name.
"""

from breathvl.airway.naming.namer import name_tree
from breathvl.airway.naming.result import NamingResult, NamingSummary

__all__ = ["NamingResult", "NamingSummary", "name_tree"]

import ast, pathlib, sys, collections
root = pathlib.Path(sys.argv[1])
mods = {}
for p in root.rglob("*.py"):
    rel = p.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__": parts = parts[:-1]
    mods[".".join(parts)] = p
def resolve(name):
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name
edges = collections.defaultdict(set)
for m, p in mods.items():
    tree = ast.parse(p.read_text())
    pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("mcengine"):
                    t = resolve(a.name); edges[m].add((t, node.col_offset > 0))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                b = pkg.split(".")
                b = b[: len(b) - node.level + 1]
                base = ".".join(b + ([base] if base else []))
            if not base.startswith("mcengine"): continue
            for a in node.names:
                full = base + "." + a.name
                t = resolve(full) if full in mods else resolve(base)
                edges[m].add((t, node.col_offset > 0))
# module-level-only cycles & any cycles
import itertools
def sccs(g):
    idx = {}; low = {}; st = []; on = set(); out = []; c = [0]
    def strong(v):
        idx[v] = low[v] = c[0]; c[0] += 1; st.append(v); on.add(v)
        for w in g.get(v, ()):
            if w not in idx: strong(w); low[v] = min(low[v], low[w])
            elif w in on: low[v] = min(low[v], idx[w])
        if low[v] == idx[v]:
            comp = []
            while True:
                w = st.pop(); on.discard(w); comp.append(w)
                if w == v: break
            if len(comp) > 1: out.append(comp)
    sys.setrecursionlimit(10000)
    for v in list(g): 
        if v not in idx: strong(v)
    return out
def top(m):  # collapse to subpackage
    parts = m.split(".")
    return ".".join(parts[:2])
gall = {m: {t for t, _ in ts if t != m} for m, ts in edges.items()}
print("module cycles (all imports):", sccs(gall))
gp = collections.defaultdict(set)
for m, ts in gall.items():
    for t in ts:
        if top(t) != top(m): gp[top(m)].add(top(t))
print("package cycles:", sccs(gp))
for k in sorted(gp): print(k, "->", sorted(gp[k]))

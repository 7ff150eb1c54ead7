"""Writes the seed inputs of the `checkpoint` fuzz target into ./checkpoint/ (stdlib only).

Odd first byte: the rest is a data.pkl (a small state dict, a Lightning-style checkpoint with an
AttributeDict, big ints, bytes, sets; protocols 2 and 4) made by Python's own pickler with stand-in
torch globals. Even first byte: a whole file (a torch zip, a safetensors header).
Run from this directory: python3 make_seeds.py
"""
import pickle, sys, types, collections, io, zipfile, struct, json
torch = types.ModuleType('torch'); utils = types.ModuleType('torch._utils')
sys.modules['torch'] = torch; sys.modules['torch._utils'] = utils
def _rebuild_tensor_v2(*a): pass
_rebuild_tensor_v2.__module__ = 'torch._utils'; utils._rebuild_tensor_v2 = _rebuild_tensor_v2
def _rebuild_parameter(*a): pass
_rebuild_parameter.__module__ = 'torch._utils'; utils._rebuild_parameter = _rebuild_parameter
class Storage:
    def __init__(self, cls, key, numel): self.cls, self.key, self.numel = cls, key, numel
for n in ['FloatStorage', 'LongStorage', 'IntStorage', 'HalfStorage']:
    c = type(n, (), {}); c.__module__ = 'torch'; setattr(torch, n, c)
class T:
    def __init__(self, st, off, size, stride): self.args = (st, off, size, stride, False, collections.OrderedDict())
    def __reduce__(self): return (_rebuild_tensor_v2, self.args)
class P:
    def __init__(self, t): self.t = t
    def __reduce__(self): return (_rebuild_parameter, (self.t, True, collections.OrderedDict()))
class Pk(pickle.Pickler):
    def persistent_id(self, o):
        if isinstance(o, Storage): return ('storage', getattr(torch, o.cls), o.key, 'cpu', o.numel)
        return None
def dump(o):
    b = io.BytesIO(); Pk(b, protocol=2).dump(o); return b.getvalue()
s0 = Storage('FloatStorage', '0', 16); s1 = Storage('FloatStorage', '1', 64); s2 = Storage('IntStorage', '2', 1); s3=Storage('LongStorage','0',8)
sd = collections.OrderedDict()
sd['cvrecon.cnn2d.conv0.0.weight'] = T(s1, 0, (4, 4, 2, 2), (16, 4, 2, 1))
sd['cvrecon.cnn2d.conv0.1.weight'] = T(s0, 0, (8,), (1,))
sd['cvrecon.cnn2d.conv0.1.bias'] = T(s0, 8, (8,), (1,))
sd['cvrecon.cost_volume.mlp.net.2.weight'] = T(s1, 0, (8, 8), (1, 8))
sd['cvrecon.upsampler.upsample_mul'] = T(s2, 0, (1,), (1,))
sd['cvrecon.cnn2d.conv0.1.num_batches_tracked'] = T(s3, 0, (), ())
sd['p'] = P(T(s0, 2, (2, 3), (3, 1)))
class AttributeDict(dict): pass
AttributeDict.__module__ = 'lightning_fabric.utilities.data'
for name in ['lightning_fabric', 'lightning_fabric.utilities', 'lightning_fabric.utilities.data']:
    sys.modules[name] = types.ModuleType(name)
sys.modules['lightning_fabric.utilities.data'].AttributeDict = AttributeDict
sys.modules['lightning_fabric'].utilities = sys.modules['lightning_fabric.utilities']
sys.modules['lightning_fabric.utilities'].data = sys.modules['lightning_fabric.utilities.data']
ck = {'epoch': 1, 'pytorch-lightning_version': '2.4.0', 'state_dict': sd,
      'hyper_parameters': AttributeDict(config={'attn_heads': 2, 'num_depth_bins': 32, 'x': [1.5, None, True, b'b', (1, 2), {3}]}),
      'big': 2**80, 'neg': -5, 'f': 0.25}
seeds = {'sd': dump(sd), 'lightning': dump(ck), 'p4': None}
b = io.BytesIO(); Pk(b, protocol=4).dump(ck); seeds['p4'] = b.getvalue()
for k, v in seeds.items(): open(f'checkpoint/odd_{k}', 'wb').write(b'\x01' + v)
# even mode: whole files
zb = io.BytesIO()
with zipfile.ZipFile(zb, 'w', zipfile.ZIP_STORED) as z:
    z.writestr('archive/data.pkl', seeds['lightning'])
    z.writestr('archive/data/0', bytes(64)); z.writestr('archive/data/1', bytes(256)); z.writestr('archive/data/2', bytes(4))
    z.writestr('archive/byteorder', 'little')
open('checkpoint/even_zip', 'wb').write(b'\x00' + zb.getvalue())
hdr = json.dumps({'a': {'dtype': 'F32', 'shape': [2, 2], 'data_offsets': [0, 16]}, 'b': {'dtype': 'I64', 'shape': [], 'data_offsets': [16, 24]}, '__metadata__': {'format': 'cvrecon-model/1', 'config': '{}'}}).encode()
hdr += b' ' * (-len(hdr) % 8)
open('checkpoint/even_st', 'wb').write(b'\x00' + struct.pack('<Q', len(hdr)) + hdr + bytes(24))
print({k: len(v) for k, v in seeds.items()})

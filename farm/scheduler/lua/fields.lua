-- Read only: a few hash fields of many jobs, as one JSON text (one bulk reply: a
-- client parses one string instead of a reply element per value). ARGV[3]: n, the
-- number of field names that follow; then job ids. Returns a JSON array of the n
-- values of each job in turn (false for a missing field or job).
local n = tonumber(ARGV[3])
local names = {}
for i = 1, n do names[i] = ARGV[3 + i] end
local out = {}
for i = 4 + n, #ARGV do
  local v = redis.call('HMGET', jkey(ARGV[i]), unpack(names))
  for j = 1, n do out[#out + 1] = v[j] end
end
if #out == 0 then return '[]' end
return cjson.encode(out)

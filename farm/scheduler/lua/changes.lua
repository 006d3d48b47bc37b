-- Read only: which jobs the run's history names after a point, compactly (a reader
-- that only needs to know what to re-read, not each event's fields). ARGV[3]: run,
-- ARGV[4]: stream id to read after ('-': from the start), ARGV[5]: at most this many
-- entries. Returns one JSON text (one reply to parse): [last entry id read ('' if
-- none), then job, ms for each entry].
local key = rkey(ARGV[3], 'events')
local start = ARGV[4] == '-' and '-' or '(' .. ARGV[4]
local rows = redis.call('XRANGE', key, start, '+', 'COUNT', tonumber(ARGV[5]))
local out = {''}
for _, row in ipairs(rows) do
  local f, job, ts = row[2], '', '0'
  for i = 1, #f, 2 do
    if f[i] == 'job' then job = f[i + 1] elseif f[i] == 'ts' then ts = f[i + 1] end
  end
  out[#out + 1] = job
  out[#out + 1] = ts
end
if #rows > 0 then out[1] = rows[#rows][1] end
return cjson.encode(out)

-- Read only: the run's numbers for an overview, from its counters (common.lua), one
-- consistent snapshot in one round trip whatever the run's size. ARGV[3]: run,
-- ARGV[4]: throughput window (ms, at most an hour: the frames per second are kept
-- that long). Returns one JSON text (a run of thousands of sequences has hashes of
-- thousands of fields: one string parses far faster than their reply elements):
-- [now, window start, counts, tally, failed_by_class, excluded_by_reason (each a flat
-- HGETALL; an empty one comes as {}), ground-truth suspects, jobs that entered
-- 'succeeded' since the window start and are still there, their frames, window end].
-- The window ends now, or once every job is terminal at the run's last one (so a
-- finished run's throughput stays what it was); it starts a window before its end, or
-- at the run's creation if that is later.
local run, window = ARGV[3], tonumber(ARGV[4])
local counts = redis.call('HGETALL', rkey(run, 'counts'))
local c = {}
for i = 1, #counts, 2 do c[counts[i]] = tonumber(counts[i + 1]) end
local total = c['total'] or 0
local terminal = (c['succeeded'] or 0) + (c['failed'] or 0) + (c['excluded'] or 0)
local finish = NOW
if total > 0 and terminal == total then
  finish = 0
  for _, st in ipairs({'succeeded', 'failed', 'excluded'}) do
    local last = redis.call('ZREVRANGE', rkey(run, 'st:' .. st), 0, 0, 'WITHSCORES')
    if last[2] and tonumber(last[2]) > finish then finish = tonumber(last[2]) end
  end
  if finish == 0 or finish > NOW then finish = NOW end
end
local since = finish - window
local created = tonumber(redis.call('HGET', P .. ':run:' .. run, 'created_at') or '')
if created and created > since then since = created end
local succ = rkey(run, 'st:succeeded')
local jobs = redis.call('ZCOUNT', succ, since, finish)
local frames = 0
local b0, nowb = math.floor(since / 1000), math.floor(finish / 1000)
-- The window's first second is only partly in it: those jobs one by one (the frames
-- they counted with, in their tally).
for _, id in ipairs(redis.call('ZRANGEBYSCORE', succ, since, '(' .. ((b0 + 1) * 1000))) do
  local t = redis.call('HGET', jkey(id), 'tally')
  if t then frames = frames + cjson.decode(t)[1] end
end
if nowb > b0 then
  local fields = {}
  for b = b0 + 1, nowb do fields[#fields + 1] = b end
  local key = rkey(run, 'done_frames')
  for i = 1, #fields, 1000 do
    local part = {unpack(fields, i, math.min(i + 999, #fields))}
    for _, v in ipairs(redis.call('HMGET', key, unpack(part))) do
      if v then frames = frames + tonumber(v) end
    end
  end
end
return cjson.encode({NOW, since, counts,
  redis.call('HGETALL', rkey(run, 'tally')),
  redis.call('HGETALL', rkey(run, 'failed_by_class')),
  redis.call('HGETALL', rkey(run, 'excluded_by_reason')),
  redis.call('ZCARD', rkey(run, 'gt_suspect')),
  jobs, frames, finish})

-- An operator archives a run. ARGV[3..4]: run, who; ARGV[5..]: the suffixes of the
-- run's own keys (<prefix>:run:<run>:<suffix>). The run leaves the ledger's run set and
-- each of its keys (the run's hash and keys, its jobs and their attempts, its control
-- keys) is renamed under <prefix>:ctl:archived:<run>:<n>:, n the run's archive count,
-- so nothing is lost and a run submitted again under the name starts afresh.
-- The record, <prefix>:ctl:archive:<run> (a control key: a worker's Redis user may
-- read but not write it), is written first, so a user refused it changes nothing.
-- Refused while a job of the run runs, and while jobs wait (planned, queued) in a run
-- that is not paused: a paused run with nothing running has no worker on it.
-- Returns {'ok', n, jobs, keys}, {'missing', ''}, {'running', count} or
-- {'unpaused', count of planned and queued jobs}.
local run, who = ARGV[3], ARGV[4]
local runkey = P .. ':run:' .. run
if redis.call('EXISTS', runkey) == 0 then return {'missing', ''} end
local running = redis.call('ZCARD', rkey(run, 'st:running'))
if running > 0 then return {'running', running} end
local waiting = redis.call('ZCARD', rkey(run, 'st:planned')) + redis.call('ZCARD', rkey(run, 'st:queued'))
local ctl = P .. ':ctl:run:' .. run
if waiting > 0 and redis.call('HGET', ctl, 'paused') ~= '1' then return {'unpaused', waiting} end
local record = P .. ':ctl:archive:' .. run
local n = redis.call('HINCRBY', record, 'count', 1)
local dest = P .. ':ctl:archived:' .. run .. ':' .. n .. ':'
local plen = string.len(P) + 2
local moved = 0
local function move_key(k)
  if redis.call('EXISTS', k) == 1 then
    redis.call('RENAME', k, dest .. string.sub(k, plen))
    moved = moved + 1
  end
end
local ids = redis.call('ZRANGE', rkey(run, 'jobs'), 0, -1)
for _, id in ipairs(ids) do
  move_key(jkey(id))
  move_key(jkey(id) .. ':attempts')
  redis.call('ZREM', RETRIES, id)
  redis.call('ZREM', LEASES, id)
end
move_key(runkey)
for i = 5, #ARGV do move_key(rkey(run, ARGV[i])) end
move_key(ctl)
move_key(P .. ':ctl:priority:' .. run)
move_key(xkey(run))
redis.call('SREM', P .. ':runs', run)
local at = NOW
redis.call('HSET', record, 'by', who, 'at', at, 'jobs', #ids, 'keys', moved, 'under', dest,
  tostring(n), cjson.encode({by = who, at = at, jobs = #ids, keys = moved, under = dest}))
return {'ok', n, #ids, moved}

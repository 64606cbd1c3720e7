# @package tracking
enabled: true       # write run.rrd (rerun recording) and the PNG figure
rrd: run.rrd
figure: satisfaction.png
spawn: false        # also open a live rerun viewer (needs a display)
points: null        # initial states whose certified bound result.json reports, e.g. [[-1,1]]
